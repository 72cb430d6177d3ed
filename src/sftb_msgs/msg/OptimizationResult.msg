# Outcome of one co-design run.
string STATUS_CONVERGED = "converged"
string STATUS_INFEASIBLE = "infeasible"
string STATUS_FAILED = "failed"
string STATUS_CANCELED = "canceled"

std_msgs/Header header
string mode                      # "controller" or "integrated"
string status                    # one of STATUS_*
string message                   # verdict, binding constraints, push decision
PIGains initial_gains
PIGains final_gains
PlantParameters initial_parameters
PlantParameters final_parameters
float64 initial_iae              # objective at the start [Pa*s for IAE]
float64 final_iae                # objective at the result [Pa*s for IAE]
float64 improvement              # (initial - final) / initial [1]
float64 live_iae                 # objective of the live verification trial (NaN: not verified)
string loop_model                # "continuous" or "deployed"
float64 period_s                 # controller period the design was made for [s]
uint32 delay_samples             # command delay the design was made for [samples]
string sensitivity_band          # band of the sensitivity maxima: "hz" (1-50 Hz, w=2*pi*f) or "thesis"
string[] sensitivity_names       # parameter names of the values below
float64[] sensitivity_values     # final max |S_p(jw)| over the band [1]
float64 gain_margin_db           # final design, deployed loop [dB] (inf when no phase crossing)
float64 phase_margin_deg         # final design, deployed loop [deg] (inf when no gain crossing)
bool constraints_satisfied
string[] binding                 # constraints active at the result
uint64 evaluations               # objective evaluations [count]
float64 wall_time_s              # wall time [s]
bool pushed                      # gains were set on the controller
string mcap_path                 # recording of the run
string report_path               # the run's self-contained HTML report (loop views, constraints, verification)
