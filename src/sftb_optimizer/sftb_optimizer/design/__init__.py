"""Pure design code: simulation, co-design, sensitivities, robustness, metrics, disturbances."""
