# One step of a co-design's convergence history, as an optimize-*.mcap file carries it on
# /optimization/history (logged at `evaluation` seconds: that file's time base is the
# evaluation count, one second per objective evaluation).
std_msgs/Header header          # stamp: evaluation seconds (see above)
uint64 evaluation               # objective evaluations so far [count]
float64 best_objective          # best objective so far [Pa*s for IAE] (NaN: none feasible yet)
float64 constraint_violation    # max constraint violation of the current best [1]
