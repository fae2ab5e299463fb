train: {epochs: 150, eval_every: 50, eval_grid: 48, eval_ref_grid: 128, threads: 1, eval_goals: 10}
roadmap: {nodes: 20000, neighbours: 128, weight: 1.0, stretch: 0.02}
