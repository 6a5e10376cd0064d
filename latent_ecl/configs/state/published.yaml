# The published Chemical benchmark (CDL's and ECL's setting): the public CDL sampler's weak, noisy
# mechanisms, acting within the step, on the `cpu` budget's model. Its weakest true edges carry
# 0.03-0.06 nats on collider and full, down to 0.017 on a random graph (graph_seed 27) and 0.008 at
# 10 objects (population one-step CMI), so a fixed 0.02-nat threshold lets the estimator's noise
# decide the edges near it (issue 36). The settings:
# - the edge test decides (mask.decision=test, ecl/masks/edge_test.py): an edge is kept where its
#   permuted CMI on held-out transitions is significant against its permutation null, corrected over
#   the d x (d + 1) edges by Benjamini-Hochberg at 0.05 (the defaults mask.correction=bh, alpha=0.05),
#   and is at least mask.test_min_cmi = 0.002 nats (the default: a model leans on some non-parents by
#   1e-5-1e-4 nats, significant on a large pool); a test every 1000 model updates; the test's
#   estimates are the mask's scores, so no EMA estimates (mask.every=0);
# - kept from the threshold preset (commit 4297e37, measured there at 6K env steps): one model update
#   per env step (at cpu's 0.25 the weak edges stayed under the threshold); 30% of Step 1's episodes
#   held out (cpu: 10%), the test's pool; the permuted CMI estimate (the drop-one estimate is biased
#   upwards on the continuous noise targets: false edges at 0.02-0.04 nats); the model lr 2e-3 decayed
#   (cosine) to 2e-4 (a constant 2e-3 grew false edges on collider's positions, a constant 1e-3 needed
#   ~5K updates for full's weakest edges);
# - a one-step model loss (pred_steps 1; cpu: 2);
# - 10K env steps: 2K random, Step 1 to 8K (6K model updates, the lr decayed over all of them), Step 2
#   to 10K.
# Measured with these settings (ecl-con, seed 0, one run at a time beside other work on the 2 shared
# cores, load 1.7-5.0; no report yet): chemical-full F1 1.00 (640 s); chemical-random graph_seed=27
# F1 0.94 (precision 1.00, recall 0.89, ROC AUC 0.99; 831 s); chemical-full with env.num_objects=10
# F1 0.72 (precision 0.93, recall 0.59; 1,983 s). Not yet measured: collider, seeds 1-2, other random
# graphs, the other agents. docs/results/chemical-published is the threshold preset's report.
extends: cpu
env_families: [chemical]
steps: 10000
ckpt_every: 1000
env: {mechanisms: cdl, instantaneous: true}
dynamics: {updates_per_step: 1, heldout_fraction: 0.3, pred_steps: 1, lr: 2.0e-3, lr_final: 2.0e-4,
           lr_decay_updates: 6000}
mask: {estimate: permute, decision: test, test_every: 1000, every: 0}
pipeline: {step1_steps: 8000, step2_steps: 2000}
