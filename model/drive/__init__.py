"""Driving: planning metrics (L2, collisions, NeuroNCAP scores) and the closed-loop simulator that the
evaluation and the viewer's replay both run."""
