"""Evaluation: the paper's metrics, baselines and tables as pure functions, and the run that fills them.

- ``metrics``: yes/no parsing, binary scores (accuracy, precision, recall, F1), per-class reports;
- ``existence``: existence questions parsed back to (class, status, view) and the paper's ±51.2 m filter;
- ``language``: BLEU/ROUGE-L/METEOR/CIDEr through pycocoevalcap, DriveLM's submission format and its
  official accuracy and coordinate-match scores;
- ``ego3d_eval``: Ego3D MCQ accuracy per category and numeric distance L1;
- ``planning``: open-loop L2 (both conventions), collision rate, NeuroNCAP score and its aggregation;
- ``baselines``: majority class, region-masked linear probe, detection rule;
- ``tables``: markdown tables in the paper's layouts, next to the paper's numbers;
- ``qa_eval``: the questions each QA section asks, one answering pass per model (BEV prefix cache),
  the baselines fitted on the train split;
- ``options`` (caps and run options), ``sections`` (each section's results), ``rows`` (table rows from
  them), ``claims`` (the paper's claims judged on those rows), ``results_json`` and ``report``
  (results.json; tables.md, the README and the plots): the parts of a run's output, by job;
- ``open_loop``, ``closed_loop``: the planning evaluations (logged futures; re-rendered scenarios);
- ``run`` (``python -m model.eval``): the whole evaluation, one function per table section, written
  atomically to a results folder with ``plots`` (matplotlib PNGs).
"""
