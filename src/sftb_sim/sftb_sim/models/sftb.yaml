# Stamp-based fuser test bed (SFTB): thesis Eq. 8-13, Table 1 (nominal design).
#
# A lumped mass-spring-damper chain, read by sftb_sim.chain (schema in its module docstring).
# Displacements are positive downwards; gravity is dropped (an offset, thesis p. 27).
# The parameter names are the fields of sftb_sim.plant.PlantParameters, so a chain model
# built from this file takes any PlantParameters values (ChainModel.replace) and gives the
# matrices of plant.physical_state_space / plant_with_sensor to rounding (tests/unit/test_chain.py).
# The order of the springs and dampers is the order of the terms in Eq. 10, so that the sums
# on the diagonal of A are formed in the same order as in plant.py.

model: sftb
description: >-
  Cam, lever (m1), large spring (k12), stamp (m2) on its small support springs (ks), sample
  (kt, bt), load-cell platform (m3) on the capacitive load cell (kc). Input: cam displacement
  command [V], 1 V == 1 m through the cam shaft's flex k0. Output: pressure kc*x3/cs [Pa].
channels: [sftb]

parameters:
  m1: {value: 0.280, unit: kg, note: "lever at the top of the large spring (Table 1, weighed)"}
  m2: {value: 1.700, unit: kg, note: "stamp (Table 1, weighed)"}
  m3: {value: 0.4977, unit: kg, note: "platform above the load cell (Table 1, weighed)"}
  k0: {value: 60577.0, unit: N/m, note: "flex of the cam shaft, Eq. 14 (prismatic steel beam)"}
  k12: {value: 17512.0, unit: N/m, note: "large spring (spring specification)"}
  ks: {value: 630.0, unit: N/m, note: "small springs supporting the stamp (specification)"}
  kc: {value: 1.05e9, unit: N/m, note: "load cell (product documentation)"}
  kt: {value: 1.0e9, unit: N/m, note: "sample compression (estimate, within a power of ten)"}
  b1: {value: 100.0, unit: N*s/m, note: "friction of the lever (estimate)"}
  b2: {value: 1000.0, unit: N*s/m, note: "friction of the stamp (estimate)"}
  bt: {value: 1.0, unit: N*s/m, note: "damping of the sample (estimate)"}
  cs: {value: 0.001, unit: m^2, note: "cross-sectional area of the sample"}
  sensor_gain: {value: 1.0, unit: "1", note: "load-cell gain K of Eq. 13 (unity in simulation)"}
  sensor_pole: {value: 0.1, unit: rad/s, note: "load-cell pole of Eq. 13 (1 kg decay test)"}
  noise_variance: {value: 3.0, unit: Pa^2, note: "sensor noise (thesis, Chapter 3)"}

bodies:
  - {name: lever, mass: m1}
  - {name: stamp, mass: m2}
  - {name: platform, mass: m3}

springs:
  - {name: cam_shaft, rate: k0, between: [lever, cam]}
  - {name: large_spring, rate: k12, between: [lever, stamp]}
  - {name: support_springs, rate: ks, between: [stamp, ground]}
  - {name: sample, rate: kt, between: [stamp, platform]}
  - {name: load_cell, rate: kc, between: [platform, ground]}

dampers:
  - {name: lever_friction, rate: b1, between: [lever, ground]}
  - {name: sample_damping, rate: bt, between: [stamp, platform]}
  - {name: stamp_friction, rate: b2, between: [stamp, ground]}

# The cam displaces the far end of the cam-shaft spring by gain * u (1 V == 1 m, Eq. 11).
actuator: {name: cam, kind: displacement, gain: 1.0}

load_cell: {spring: load_cell, area: cs}

# Capacitive load cell, H(s) = K s/(s + p) (Eq. 13): its output decays to zero at steady state.
sensor: {kind: capacitive, gain: sensor_gain, pole: sensor_pole, noise_variance: noise_variance}
