# Example parameters of sftb-bridge for a CAN rig described by sftb_rig.dbc (next to this
# file). Run from the repository root:
#   sftb-bridge --ros-args --params-file src/sftb_sim/sftb_sim/bridge/sftb_bridge.example.yaml
# The node is /sftb/bridge (the defaults of --namespace and --name). Every parameter is
# listed with its default by `sftb-bridge --help`; relative paths are relative to the
# working directory.
/sftb/bridge:
  ros__parameters:
    adapter: can                  # can | udp | nidaqmx | labjack
    period: 0.001                 # sample period of the rig = controller period [s]
    watchdog_periods: 20          # no valid sample for 20 ms -> actuator to safe_command_v
    command_watchdog_periods: 20  # no command for 20 ms -> actuator to safe_command_v
    safe_command_v: 0.0           # [V]
    noise_variance: 3.0           # published as FluidPressure.variance [Pa^2]
    stats_period_s: 10.0          # counters logged every 10 s and at exit

    # CAN bus (python-can)
    can_interface: socketcan
    can_channel: can0
    can_bitrate: 500000           # [bit/s]; 0 keeps the interface's setting

    # Load cell and command from the DBC file. Leave a *_message empty to use the built-in
    # layout of that direction instead (load_frame_* / command_frame_* parameters), e.g.
    #   load_frame_id: 0x100, load_frame_length: 8, load_frame_byte_offset: 0,
    #   load_frame_bits: 24, load_frame_signed: true, load_frame_byte_order: little,
    #   load_frame_scale: 0.01, load_frame_offset: 0.0
    # and, when the frame carries the DAQ's sample counter (samples then stamped on the rig's
    # sample clock, lost frames counted as gaps), e.g.
    #   load_frame_counter_bits: 16, load_frame_counter_byte_offset: 5
    dbc_file: src/sftb_sim/sftb_sim/bridge/sftb_rig.dbc
    load_message: LoadCell        # name, or frame id such as "0x100"
    load_signal: LoadCellReading  # [mV]
    command_message: ActuatorDemand
    command_signal: DemandVoltage # [V]

    # Calibration: pressure [Pa] = reading [mV] * 250 - 120; valid within [-5e3, 1.5e5] Pa.
    pressure_gain: 250.0
    pressure_offset: -120.0
    p_min: -5000.0
    p_max: 150000.0
    # Command: demand [V] = command [V] * 1 + 0, clipped to [-5, 5] V (the DBC allows +-8 V).
    command_gain: 1.0
    command_offset: 0.0
    command_raw_min: -5.0
    command_raw_max: 5.0

    # UDP DAQ box instead (adapter: udp); datagram format in sftb_sim/bridge/daq.py.
    udp_bind_address: 127.0.0.1
    udp_bind_port: 15800
    udp_peer_address: 127.0.0.1
    udp_peer_port: 15801
