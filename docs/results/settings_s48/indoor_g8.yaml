train: {epochs: 150, eval_every: 50, eval_grid: 48, eval_ref_grid: 128, threads: 1, eval_goals: 10}
model: {groups: 8}
