# img2cadseq sweep: the search space and the settings. A --config file replaces a stage's
# whole search space when it names that stage (so `align: {lam: ...}` sweeps lam alone)
# and overrides the settings key by key.
#
# A parameter is one of:
#   {uniform: [low, high]}     {loguniform: [low, high]}   (low > 0)
#   {randint: [low, high]}     (integers low..high-1)
#   {choice: [v1, v2, ...]}    (sampled)      {grid: [v1, v2, ...]}  (every value, each num_samples times)

align:                                      # --stage align: trained, one Ray Train run per trial
  lam: {uniform: [0.2, 0.9]}                # resampling mix lambda (saliency share); default 0.5
  beta: {loguniform: [1.0, 20.0]}           # importance sharpness beta; default 5
  temperature: {loguniform: [0.01, 0.2]}    # InfoNCE temperature init; default 0.07 (CLIP's), cpu 0.03
  learnable_temperature: {choice: [true, false]}
  importance_weight: {loguniform: [0.3, 3.0]}   # optional; default 1

sampler:                                    # --stage sampler: inference only
  guidance: {uniform: [1.0, 3.0]}           # classifier-free guidance scale; default 1 (none)
  truncation: {uniform: [0.6, 1.0]}         # kept probability mass; default 0.8
  steps: {choice: [10, 20, 50]}             # sampler steps; default 10
  candidates: {choice: [2, 4, 8]}           # sampled and ranked per input; default 8

settings:
  max_concurrent_trials: 2
  trial_cpus: 0.05            # each trial's own process (it builds the bank and scores the trial)
  cpus_per_worker: 0.95       # a training trial's one Ray Train worker (sampler trials: trial_cpus + this)
  reports: 4                  # held-out retrieval reports per training trial: ASHA's rungs
  grace_period: 2             # ASHA: reports before a trial can be stopped (1 stops on a few steps' noise)
  reduction_factor: 2         # ASHA: keep the best 1/reduction_factor at each rung
  heldout_models: 8           # the held-out set of the Chamfer objective
  heldout_split: val          # its split (and the retrieval's); test, then train, when it holds < 2
  objective_candidates: 4     # candidates per held-out model when a training trial is scored
  objective_steps: 10         # sampler steps then
  objective_seeds: 2          # independent draws of candidates per held-out model (all trials: the same)
  invalid_chamfer: 1.0        # the Chamfer a held-out model without a valid candidate counts as
  diffusion_steps: -1         # steps adapting the run's diffusion model to a trial's embedding
                              # (-1: as many as the profile's diffusion stage, capped by --max-steps;
                              # 0: the run's model as it is, trained on another embedding)
  include_default: true       # the first trial is the profile's defaults (the baseline)
  seed: 0
