train: {epochs: 250, eval_every: 50, eval_grid: 128, eval_ref_grid: 1024, threads: 1, eval_goals: 10, snapshots: 100}
roadmap: {nodes: 0}
loss: {normal: false}
