"""Classical baselines: fast marching and OMPL."""
