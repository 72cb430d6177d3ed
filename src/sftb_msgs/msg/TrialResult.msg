# One chirp trial through the live loop (twin or rig).
string STATUS_OK = "ok"
string STATUS_ABORTED = "aborted"
string STATUS_FAILED = "failed"
string STATUS_UNSTABLE = "unstable"   # diverged or persistently saturated (sftb_optimizer.trials.checks)

std_msgs/Header header          # stamp: when the trial ended
string trial_id
ChirpProfile profile
PIGains gains
PlantParameters parameters      # the twin's parameters (rig: the last known model)
float64 period_s                # controller period [s]
uint32 delay_samples            # command delay [samples]
float64 iae                     # integral of |e| [Pa*s]
float64 ise                     # integral of e^2 [Pa^2*s]
float64 itae                    # integral of t*|e| [Pa*s^2]
float64 itse                    # integral of t*e^2 [Pa^2*s^2]
float64 max_abs_error_pa        # max |e| [Pa]
uint64 samples                  # samples in the metrics [count]
float64 saturated_fraction      # fraction of samples with the command saturated [1]
bool diverged                   # error envelope beyond 100 x the reference (the offline divergence limit)
string mcap_path                # recording of this trial
string source                   # "twin" or "rig"
string status                   # one of STATUS_*
string message                  # reason when not ok
