# A disturbance-rejection trial (sftb_optimizer.design.disturbance.DisturbanceTrial): hold a constant
# reference from rest while the disturbance signals act.
float64 reference_pa         # constant pressure reference [Pa] (> 0; 0: the nominal one)
float64 duration_s           # trial duration [s]; 0: the description's nominal trial (its
                             # trial section and nominal signals) with the fields given here
                             # replacing its parts (a listed signal replaces its input's)
uint32 noise_seed            # seed of the sensor noise (channel i: seed + i mod 2**32)
float64 band_fraction        # recovery band as a fraction of reference_pa (0: default 0.02)
float64 settle_window_s      # steady window when nothing turns [s] (0: default 0.5)
DisturbanceSignal[] signals  # with duration_s > 0: inputs not listed stay at zero
