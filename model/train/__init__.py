"""Training: detection pretraining, projector alignment, semantic distillation, planning heads and the
paper's ablations, behind one CLI (``python -m model.train STAGE ...``, see ``__main__``)."""
