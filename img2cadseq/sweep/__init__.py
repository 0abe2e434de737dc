"""Hyperparameter sweeps on Ray Tune (`img2cadseq sweep`, `python jobs/sweep.py`).

- `space`: the search space and the sweep's settings, read from a config file
  (`default.yaml` here holds the defaults) and checked before anything starts;
- `objective`: the held-out point-conditioned Chamfer, through the whole chain;
- `trials`: one trial of the alignment stage (a real Ray Train run) or of the sampler;
- `outputs`: results.csv, best.json, summary.json and objective.png from Tune's results;
- `driver`: the Tuner (ASHA on the held-out retrieval), resume, the outputs.
"""
