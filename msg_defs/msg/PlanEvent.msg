# One PlanPath call, for logging and bags (bags cannot hold service types): the request's
# fields, the response's fields, and timing. error_code uses ntrl_msgs/srv/PlanPath's constants.

# When the request arrived, and the whole service latency (seconds, request in -> response out).
builtin_interfaces/Time stamp
float64 latency

# --- request
sensor_msgs/JointState start
sensor_msgs/JointState goal
string requested_planner
float64 allowed_planning_time
# Number of obstacle points the request carried (the cloud itself is not repeated here).
uint32 obstacle_points

# --- response
int32 error_code
string message
float64 planning_time
string planner
trajectory_msgs/JointTrajectory trajectory
