# Agent -> config layer (applied after the preset and env-family layers, before CLI overrides).
# CDL and REG are the ECL pipeline without Step 2 and without the curiosity bonus (SPEC §6.4);
# MLP and GNN replace the factored model by a dense one. All share the planner and budgets.
ecl:
  mask: {kind: con}
ecl-con:
  mask: {kind: con}
ecl-sco:
  mask: {kind: sco}
ecl-cit:
  mask: {kind: cit}
cdl:
  mask: {kind: con}
  pipeline: {step2: false, collection: random, shaping: none}
reg:
  mask: {kind: sco}
  pipeline: {step2: false, collection: random, shaping: none}
mlp:
  model: {kind: mlp}
  mask: {kind: none}
  pipeline: {step2: false, collection: random, shaping: none}
gnn:
  model: {kind: gnn}
  mask: {kind: none}
  pipeline: {step2: false, collection: random, shaping: none}
