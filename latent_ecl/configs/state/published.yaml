# The published Chemical benchmark (CDL's and ECL's setting): the public CDL sampler's weak, noisy
# mechanisms, acting within the step, on the `cpu` budget's model. Its weakest true edges carry
# 0.03-0.06 nats against the 0.02 threshold, so the learner needs, as measured (README):
# - one model update per env step (cpu's 0.25 leaves the weak edges below the threshold at 10K steps);
# - 30% of Step 1's episodes held out for the CMI estimates (cpu: 10%);
# - the permuted CMI estimate: dropping an input from the max-aggregation biases the estimate of
#   continuous noise targets upwards (false edges at 0.02-0.04 nats); shuffling it does not;
# - a model learning rate of 2e-3 decayed (cosine) to 2e-4 over Step 1's 3K model updates: at a constant
#   1e-3 the weakest edges of full need ~5K updates; at a constant 2e-3 they need 3K, but false edges onto
#   collider's noise targets (the positions) grow through Step 1 (precision 0.69-0.90) until Step 2.
# A run is 6K env steps: Step 1 to 5K (3K model updates after the 2K random steps), then Step 2.
# Measured over 3 seeds (docs/results/chemical-published), two runs at a time on 2 cores: ecl-con ends at
# F1 1.00 on collider and full in every seed, 540-610 s a run; ROC AUC 1.00 from 3K env steps on; a single
# false edge in 3 of the 6 runs at 4K, gone by 5K. cdl (no Step 2: it trains the model to 6K) ends at
# 0.96-1.00 on full and 0.95-1.00 on collider.
extends: cpu
env_families: [chemical]
steps: 10000
ckpt_every: 1000
env: {mechanisms: cdl, instantaneous: true}
dynamics: {updates_per_step: 1, heldout_fraction: 0.3, pred_steps: 1, lr: 2.0e-3, lr_final: 2.0e-4,
           lr_decay_updates: 6000}
mask: {estimate: permute, decision: test, test_every: 1000, every: 0}
pipeline: {step1_steps: 8000, step2_steps: 2000}
