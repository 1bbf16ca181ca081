"""The probe's parameter table (afmsim/csrc/afm_probe_params.h) reaches both checks: the
plugin refuses, in the MJCF itself, each number the table's limits refuse in Python."""

import math

import pytest

from afmsim import Plant, _native
from afmsim.parameters import PROBE_KEYS

ROWS = {row.name.decode(): row for row in _native.probe_param_rows()}
NUMERIC = (_native.PARAM_NUMBER, _native.PARAM_INTEGER, _native.PARAM_LIST)


def _below(row) -> str:
    """A value just under the row's lower limit (at it where that end is open)."""
    v = row.lower if row.lower_open else row.lower - 1.0
    return f"{row.lower + 1.0!r} {v!r}" if row.kind == _native.PARAM_LIST else repr(v)


def test_every_key_the_model_sets_is_in_the_table_with_a_meaning():
    """The built-in MJCF configures only keys of the table (a key it sets that the table
    lacks would be refused by the plugin, or set with no unit, limit or doc), and each row
    says what it is."""
    from afmsim.plant import probe_defaults

    assert set(probe_defaults()) <= set(ROWS), set(probe_defaults()) - set(ROWS)
    for key, row in ROWS.items():
        assert row.doc.decode().strip(), key


@pytest.mark.parametrize("key", [k for k, r in ROWS.items()
                                 if r.kind in NUMERIC and math.isfinite(r.lower)])
def test_plugin_refuses_what_the_table_refuses(key):
    value = _below(ROWS[key])
    assert PROBE_KEYS[key][2](value) is not None  # Python refuses it as an override

    def edit(spec):
        plugin = next(p for p in spec.plugins if p.plugin_name == _native.PLUGIN_NAME)
        plugin.config = {**dict(plugin.config), key: value}

    with pytest.raises(ValueError, match=f"afmsim.probe: {key}=.* must be >"):
        Plant(edit=edit)


# ---------------------------------------------------------------- one name, one unit

EDGE_X_M = -(0.75e-6 + 10e-9)  # 10 nm off the grating line's edge: the cone's flank counts
TAP_Z_M = 9.89e-6  # in repulsive contact on the line (0.91 A_free, 45 nN peaks at tick 30)
TICKS = 30  # past the ring-up (2 Q / w0 = 0.4 ms) and the lock-in's settling
SIGNALS = ("stage_z_m", "lockin_amplitude_m", "lockin_phase_rad", "rms_amplitude_m",
           "mean_force_n", "peak_force_n", "min_gap_m", "surface_height_m")
#: values away from the model's (a row the MJCF leaves out has none); the strings with them
CHANGED = {"viscosity": (20.0, {}), "temperature": (300.0, {}), "servo_period": (2.2e-4, {}),
           "drive_frequency": (349.5e3, {}), "work_of_adhesion": (0.05, {"force_model": "jkr"}),
           # the instrument's probe side (all 0, off, in the model): values it shows at
           "detector_noise_density": (1e-12, {}),
           "detector_noise_corner": (2e3, {"detector_noise_density": 1e-12}),
           "sample_tilt_x": (1e-3, {}), "sample_tilt_y": (1e-3, {"drift_y": 1e-4}),
           "scanner_bow": (100.0, {}), "xz_coupling": (1e-3, {}),
           "drift_x": (1e-4, {}), "drift_y": (1e-4, {"sample_tilt_y": 1e-3}),
           "drift_z": (1e-6, {})}
# amplitude_adc_bits is an INTEGER row, no FMU parameter yet: through the FMU the ADC stays off
NO_FMU_EFFECT_YET = {"amplitude_adc_range"}


def _fmu_parameters(fmus) -> dict:
    from fmpy import read_model_description

    md = read_model_description(str(fmus["plant", "3.0"]))
    return {v.name: v for v in md.modelVariables
            if v.causality == "parameter" and v.type == "Float64"}


def _plant_run(probe: dict, period_s: float) -> list:
    plant = Plant(probe=probe)
    assert plant.servo_period_s == period_s
    plant.reset(TAP_Z_M, EDGE_X_M, 0.0)
    rows = []
    for _ in range(TICKS):
        m = plant.step(TAP_Z_M, EDGE_X_M, 0.0)
        rows.append([getattr(m, s) for s in SIGNALS])
    return rows


def _fmu_run(path, values: dict, period_s: float) -> list:
    import fmu_runner

    f = fmu_runner.FmpyFMU(path, "p")
    f.init(z_command_m=TAP_Z_M, x_command_m=EDGE_X_M, **values)
    rows = []
    for k in range(TICKS):
        f.fmu.doStep(k * period_s, period_s)
        rows.append(f.get(*SIGNALS))
    f.fmu.terminate()
    f.fmu.freeInstance()
    return rows


def test_the_fmu_parameters_are_the_tables_numbers_under_its_names_and_units(fmus):
    """Each NUMBER row of the probe's table but free_amplitude (the drive input sets it)
    is a Float64 parameter of the plant FMU, named and united as in the table (which is
    Plant's probe key and the MJCF attribute), starting at the MJCF's value."""
    from afmsim.plant import probe_defaults

    params = _fmu_parameters(fmus)
    numbers = {k for k, r in ROWS.items() if r.kind == _native.PARAM_NUMBER}
    assert set(params) == numbers - {"free_amplitude"}
    defaults = probe_defaults()
    for name, v in params.items():
        assert (v.unit or "") == ROWS[name].unit.decode() == PROBE_KEYS[name][0], name
        assert float(v.start) == float(defaults.get(name, 0.0)), name


@pytest.mark.parametrize("key", [
    pytest.param(k, marks=pytest.mark.xfail(
        strict=True, reason="its ADC's bits (an INTEGER row) are no FMU parameter yet"))
    if k in NO_FMU_EFFECT_YET else k
    for k in sorted(k for k, r in ROWS.items()
                    if r.kind == _native.PARAM_NUMBER and k != "free_amplitude")])
def test_every_fmu_parameter_reaches_the_plugin_as_plants_does(fmus, key):
    """The row set to another value through the FMU and through Plant's probe key gives
    the same tapping trajectory bit for bit, and one that the model's value does not
    give: the value reached the plugin in both, under the one name."""
    from afmsim.plant import probe_defaults

    default = float(probe_defaults().get(key, 0.0))
    value, strings = CHANGED.get(key, (1.25 * default, {}))
    period = value if key == "servo_period" else 2e-4
    base = _plant_run(dict(strings), 2e-4)
    changed = _plant_run({key: value, **strings}, period)
    assert changed != base, f"{key} = {value} changes nothing here: the test proves nothing"
    assert _fmu_run(fmus["plant", "3.0"], {key: value, **strings}, period) == changed


def _other_choice(key: str) -> str:
    from afmsim.plant import probe_defaults

    choices = ROWS[key].choices.decode().split()
    return next(c for c in choices if c != probe_defaults().get(key, choices[0]))


def test_the_fmu_strings_are_the_tables_choices(fmus):
    """Each CHOICE row but mode (the FMU runs the fast mode) is a String parameter of the
    plant FMU under its name, starting at the MJCF's choice or the first (the plugin's
    default)."""
    from fmpy import read_model_description

    from afmsim.plant import probe_defaults

    md = read_model_description(str(fmus["plant", "3.0"]))
    strings = {v.name: v.start for v in md.modelVariables
               if v.causality == "parameter" and v.type == "String"}
    choices = {k for k, r in ROWS.items() if r.kind == _native.PARAM_CHOICE} - {"mode"}
    assert set(strings) == choices | {"sample"}
    for key in choices:
        assert strings[key] == probe_defaults().get(key, ROWS[key].choices.decode().split()[0])


@pytest.mark.parametrize("key", sorted(k for k, r in ROWS.items()
                                       if r.kind == _native.PARAM_CHOICE and k != "mode"))
def test_every_fmu_choice_reaches_the_plugin_as_plants_does(fmus, key):
    value = _other_choice(key)
    changed = _plant_run({key: value}, 2e-4)
    assert changed != _plant_run({}, 2e-4), f"{key} = {value} changes nothing here"
    assert _fmu_run(fmus["plant", "3.0"], {key: value}, 2e-4) == changed


def test_measurement_fields_fmu_outputs_and_units_come_from_one_table(fmus):
    """The plant core's measurement table (afm_plant.h) names Measurement's fields after
    its time, the plant FMU's outputs in the same order, and their units."""
    from dataclasses import fields

    from fmpy import read_model_description

    from afmsim.plant import Measurement, measurement_fields

    rows = _native.measurement_rows()
    assert tuple(f.name for f in fields(Measurement))[1:] == measurement_fields()
    md = read_model_description(str(fmus["plant", "3.0"]))
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    assert [v.name for v in outputs] == [r.name.decode() for r in rows]
    for v, r in zip(outputs, rows, strict=True):
        assert (v.unit or "") == r.unit.decode(), v.name
        assert v.name.endswith({"m": "_m", "N": "_n", "rad": "_rad", "J": "_j",
                                "m/s": "_m_s"}[r.unit.decode()]), v.name  # names carry units
