# One controller step: what the PI law saw and did.
uint8 FAULT_NONE = 0
uint8 FAULT_MEASUREMENT_TIMEOUT = 1     # no measurement for watchdog_periods periods
uint8 FAULT_NON_FINITE_MEASUREMENT = 2  # NaN or inf pressure received
uint8 FAULT_STAMP_ORDER = 3             # measurement stamp went backwards or repeated, or lockstep steps skipped
uint8 FAULT_ACTUATOR = 4                # the bridge reported an actuator/rig fault
uint8 FAULT_GAINS_UNSAFE = 5            # the gains in force fail the checks on the (new) model: safe command until good gains are set
uint8 FAULT_SAMPLE_REJECTED = 6         # a sample far from the expected stamp (or a stamp 0 without a trial handshake) was dropped
uint8 FAULT_FOREIGN_PUBLISHER = 7       # another node publishes on load_cell, command or the model topic: safe command while it does

std_msgs/Header header    # stamp: the measurement sample of this step
float64 reference_pa      # reference pressure [Pa]
float64 measurement_pa    # sensed pressure [Pa]
float64 error_pa          # reference - measurement [Pa]
float64 p_term_v          # proportional term Kp*e [V]
float64 i_term_v          # integral term [V]
float64 unsaturated_v     # p_term + i_term before saturation [V]
float64 command_v         # saturated command [V]
float64 kp                # proportional gain [V/Pa]
float64 ki                # integral gain [V/(Pa*s)]
float64 period_s          # controller period [s]
bool saturated            # command was clipped
uint64 deadline_misses    # real time: steps that missed their deadline since start [count]
uint8 fault_code          # one of FAULT_*
string fault_text         # human-readable reason, empty when fault_code is FAULT_NONE
uint64 rejected_samples   # samples dropped since start (FAULT_SAMPLE_REJECTED) [count]
