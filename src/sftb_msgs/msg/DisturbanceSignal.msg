# One disturbance input's signal in a trial (an input named in the twin's description).
string KIND_STEP = "step"
string KIND_PERIODIC = "periodic"

string name             # the description's disturbance input, e.g. "sample_entry"
string kind             # one of KIND_*, the signal the input takes
float64 time_s          # step: time the step starts [s]
float64 height          # step: size [m for a displacement input, N for a force input]
float64 rpm             # periodic: rotation rate [1/min], 0 <= rpm <= the input's max_rpm
float64 amplitude       # periodic: amplitude [m or N]
float64 phase_rad       # periodic: phase at t = 0 [rad]
