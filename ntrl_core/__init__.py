"""ntrl_core: NTRL time fields for motion planning, pure PyTorch, no ROS."""
