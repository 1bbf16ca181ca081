/* afmsim: the stage servo plugin's parameters ("afmsim.stage_servo"), written once, as
 * the probe's are (afm_probe_params.h: the same columns, kinds and row type). The
 * plugin's attribute list and range checks (afm_servo.c) and the Python table
 * (afmsim/parameters.py, through afmsim_servo_param) come from it; the MJCF
 * (models/afm.xml) holds the default plant's values. Every effect of the instrument is
 * off at 0, the value the plugin takes where the MJCF leaves it out. The bounds on the
 * bits keep a converter's step above a double's resolution of the travel; those on the
 * operators keep the state small (afm_piezo.h). */
#ifndef AFM_SERVO_PARAMS_H
#define AFM_SERVO_PARAMS_H

#include "afm_probe_params.h"

/* X(name, unit, kind, lower, lower_open, upper, upper_open, choices, doc) */
#define AFM_SERVO_PARAMS(X)                                                                   \
  X(kp, "N/m", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                          \
    "the stage servo's proportional gain (sensor error to drive force)")                      \
  X(ki, "N/(m s)", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                      \
    "the stage servo's integral gain")                                                         \
  X(tau, "s", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                           \
    "the amplifier's first-order lag")                                                         \
  X(delay, "s", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                         \
    "the command's latency (a whole number of MuJoCo timesteps)")                              \
  X(servo, "", CHOICE, -AFM_UNBOUNDED, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "closed open",  \
    "closed (the PI on the position sensor) or open (the command drives the piezo through "   \
    "the amplifier, as in tube scanners)")                                                     \
  X(sensor_noise_density, "m/sqrt(Hz)", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "", \
    "the z sensor's noise, one-sided, below its bandwidth (seen by the servo and reported)")  \
  X(sensor_bandwidth, "Hz", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",             \
    "the sensor noise's first-order low-pass (0: white at the MuJoCo step rate)")             \
  X(amplifier_noise_density, "m/sqrt(Hz)", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED,  \
    "", "the amplifier's noise on the drive, as the piezo's free stroke, white at the step "  \
    "rate")                                                                                    \
  X(dac_bits, "", INTEGER, 0, AFM_CLOSED, 40, AFM_CLOSED, "",                                 \
    "the z command's DAC over the actuator's ctrlrange (0: off)")                             \
  X(sensor_adc_bits, "", INTEGER, 0, AFM_CLOSED, 40, AFM_CLOSED, "",                          \
    "the reported z sensor's ADC over the same range (0: off)")                               \
  X(hysteresis_ratio, "", NUMBER, 0, AFM_CLOSED, 1, AFM_OPEN, "",                             \
    "the piezo's largest loop width over the stroke, for a full-travel symmetric cycle "      \
    "(Prandtl-Ishlinskii)")                                                                    \
  X(hysteresis_operators, "", INTEGER, 0, AFM_CLOSED, 64, AFM_CLOSED, "",                     \
    "the play operators of the hysteresis, the linear one (threshold 0) included")           \
  X(creep_ratio, "", NUMBER, 0, AFM_CLOSED, 0.5, AFM_OPEN, "",                                \
    "the piezo's creep per decade of time after a step, over the stroke at creep_time_min")  \
  X(creep_time_min, "s", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                \
    "the start of the logarithmic creep")                                                      \
  X(creep_time_max, "s", NUMBER, 0, AFM_CLOSED, AFM_UNBOUNDED, AFM_CLOSED, "",                \
    "its end (at most 1e9 creep_time_min)")                                                    \
  X(seed, "", INTEGER, 0, AFM_CLOSED, 9007199254740992, AFM_CLOSED, "",                       \
    "the stage noises' seed")

/* The table for hosts (the probe's row type): row i, or NULL past its end. */
const afm_probe_param_row* afmsim_servo_param(int i);

#endif
