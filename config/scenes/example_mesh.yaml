dim: 3
bounds:
- [-2.0, -2.0, 0.0]
- [2.0, 2.0, 2.0]
kind: generic
name: example_mesh
mesh: example_mesh.obj
