# Progress of a time-field training run, published once per epoch and on state changes.

uint8 IDLE=0
uint8 TRAINING=1
uint8 DONE=2
uint8 FAILED=3

builtin_interfaces/Time stamp
# One of the constants above.
uint8 state
# Epochs finished so far, and the planned total (0 = unknown).
uint32 epoch
uint32 epochs
# Training loss of the last epoch (NaN before the first).
float64 loss
# Estimated relative error of the learned travel time (NaN when not measured).
float64 error_estimate
# Path of the latest checkpoint written (empty before the first).
string checkpoint_path
# Free-form detail, e.g. the failure reason when state == FAILED.
string message
