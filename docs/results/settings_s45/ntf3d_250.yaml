train: {epochs: 250, eval_every: 50, eval_grid: 48, eval_ref_grid: 128, threads: 1, eval_goals: 10}
roadmap: {weight: 1.0}
model: {kind: ntf}
loss: {td: false, normal: false, causality: false, w_eikonal_end: null}
