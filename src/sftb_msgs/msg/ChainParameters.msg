# The parameters of one channel of a chain-described twin (sftb_sim.chain, e.g. the RFTB).
std_msgs/Header header
string model            # description name, e.g. "rftb"
string channel          # channel name, e.g. "left"
string description      # full YAML text of the description file (self-contained: any reader
                        # rebuilds the model from it and the values below)
string[] names          # parameter names of the description, in file order
float64[] values        # their values [the unit each parameter declares in the description]
