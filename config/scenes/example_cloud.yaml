dim: 3
bounds:
- [-2.0, -2.0, 0.0]
- [2.0, 2.0, 2.0]
kind: generic
name: example_cloud
points: example_cloud_points.npy
point_radius: 0.05
