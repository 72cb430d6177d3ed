# One disturbance-rejection trial through the live loop, every channel.
string STATUS_OK = "ok"
string STATUS_ABORTED = "aborted"
string STATUS_FAILED = "failed"

std_msgs/Header header              # stamp: when the trial ended
string trial_id
string model                        # the twin's description name
DisturbanceProfile profile          # the trial as run (a nominal request filled in)
float64 period_s                    # controller period [s]
uint32 delay_samples                # command delay [samples]
ChannelDisturbanceResult[] channels # per channel, in the description's order
string mcap_path                    # recording of this trial
string plot_path                    # PNG: each channel's pressure vs reference, events marked
string status                       # one of STATUS_*
string message                      # reason when not ok
