# Disturbance-rejection figures of one channel (sftb_optimizer.design.disturbance.disturbance_metrics).
string channel
float64 kp                      # proportional gain [V/Pa]
float64 ki                      # integral gain [V/(Pa*s)]
float64 steady_state_error_pa   # mean error over the steady window (signed, r - y) [Pa]
float64 steady_std_pa           # standard deviation of the error over the steady window [Pa]
float64 rotation_amplitude_pa   # error amplitude at the rotation rate, steady window [Pa] (NaN: nothing turns)
float64 peak_deviation_pa       # largest |e| from the event on [Pa]
float64 recovery_time_s         # event until |e| stays within the band [s] (inf: not recovered)
float64 band_pa                 # recovery band [Pa]
float64 event_time_s            # sample time of the event [s]
float64 window_s                # steady window [s]
float64 iae                     # integral of |e| over the trial [Pa*s]
float64 ise                     # integral of e^2 [Pa^2*s]
uint64 samples                  # samples of the channel [count]
uint64 faults                   # samples answered with the safe command [count]
