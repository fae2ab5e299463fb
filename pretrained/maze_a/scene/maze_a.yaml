dim: 2
bounds:
- - 0.0
  - 0.0
- - 10.0
  - 10.0
kind: maze
name: maze_a
image: maze_a.png
