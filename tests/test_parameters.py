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
Y_M = 0.5e-6  # off the axis, so that what y scales (a tilt, the bow) shows
TAP_Z_M = 9.89e-6  # in repulsive contact on the line (0.91 A_free, 45 nN peaks at tick 30)
STATE_HEADER_BYTES = 72  # a serialized plant FMU state's header (fmu_plant.c), then doubles
TICKS = 30  # past the ring-up (2 Q / w0 = 0.4 ms) and the lock-in's settling
SIGNALS = ("stage_z_m", "lockin_amplitude_m", "lockin_phase_rad", "rms_amplitude_m",
           "mean_force_n", "peak_force_n", "min_gap_m", "surface_height_m")
#: values away from the model's (a row the MJCF leaves out has none), the rows set with them
#: and, where not the model, what they change against
CHANGED = {"viscosity": (20.0, {}), "temperature": (300.0, {}), "servo_period": (2.2e-4, {}),
           "drive_frequency": (349.5e3, {}), "work_of_adhesion": (0.05, {"force_model": "jkr"}),
           "stage.delay": (4e-4, {}), "stage.sensor_noise_density": (1e-11, {}),
           "stage.sensor_bandwidth": (2e3, {"stage.sensor_noise_density": 1e-11}),
           "stage.amplifier_noise_density": (1e-11, {}), "stage.dac_bits": (12, {}),
           "stage.sensor_adc_bits": (12, {}),
           "stage.hysteresis_ratio": (0.1, {"stage.hysteresis_operators": 5}),
           "stage.hysteresis_operators": (5, {"stage.hysteresis_ratio": 0.1}),
           "stage.creep_ratio": (0.05, {"stage.creep_time_min": 1e-4,
                                        "stage.creep_time_max": 1.0}),
           "stage.creep_time_min": (1e-4, {"stage.creep_ratio": 0.05,
                                           "stage.creep_time_max": 1.0}),
           "stage.creep_time_max": (1.0, {"stage.creep_ratio": 0.05,
                                          "stage.creep_time_min": 1e-4}),
           "stage.seed": (7, {"stage.sensor_noise_density": 1e-11}), "nmodes": (2, {}),
           "seed": (5, {"temperature": 300.0}), "detector_noise_density": (1e-13, {}),
           "detector_noise_corner": (5e3, {"detector_noise_density": 1e-13}),
           "amplitude_adc_bits": (12, {"amplitude_adc_range": 1e-7}),
           "amplitude_adc_range": (1e-7, {"amplitude_adc_bits": 12}),
           "sample_tilt_x": (0.01, {}), "sample_tilt_y": (0.01, {}), "scanner_bow": (1e3, {}),
           "xz_coupling": (0.01, {}), "drift_x": (1e-5, {}),
           # the grating is the same along y: a tilt along y shows the drift (against it)
           "drift_y": (1e-5, {"sample_tilt_y": 0.01}, {"sample_tilt_y": 0.01}),
           "drift_z": (1e-6, {})}
#: the FMU's name of a table's row: the probe's as its own, the stage servo's after stage.
TABLES = {"": ROWS, "stage.": {r.name.decode(): r for r in _native.servo_param_rows()}}
EXPOSED = {_native.PARAM_NUMBER: "Float64", _native.PARAM_INTEGER: "Int32",
           _native.PARAM_CHOICE: "String"}


def _exposed() -> dict:
    """FMU name -> (table prefix, row) of every row the plant FMU exposes."""
    return {prefix + name: (prefix, row) for prefix, rows in TABLES.items()
            for name, row in rows.items() if row.kind in EXPOSED
            and (prefix, name) not in (("", "free_amplitude"), ("", "mode"))}


def _defaults(prefix: str) -> dict:
    """The built-in MJCF's configuration of the probe ("") or of the stage servo."""
    import mujoco

    from afmsim.plant import default_model_path

    _native.load_plugin()
    name = "afmsim.stage_servo" if prefix else _native.PLUGIN_NAME
    plugins = mujoco.MjSpec.from_file(str(default_model_path())).plugins
    return next(dict(p.config) for p in plugins if p.plugin_name == name)


def _z(k: int) -> float:
    """The z command of tick k: 3 nm at 500 Hz about TAP_Z_M (the piezo's memory shows)."""
    return TAP_Z_M + 3e-9 * math.sin(2 * math.pi * k / 10)


def _plant_run(values: dict, period_s: float) -> list:
    probe = {k: v for k, v in values.items() if not k.startswith("stage.")}
    stage = {k[len("stage."):]: v for k, v in values.items() if k.startswith("stage.")}
    plant = Plant(probe=probe, stage=stage)
    assert plant.servo_period_s == period_s
    plant.reset(TAP_Z_M, EDGE_X_M, Y_M)
    rows = []
    for k in range(TICKS):
        m = plant.step(_z(k), EDGE_X_M, Y_M)
        rows.append([getattr(m, s) for s in SIGNALS])
    return rows + [len(plant.get_state())]  # a row may size the state only (a ring)


def _fmu_run(path, values: dict, period_s: float) -> list:
    import fmu_runner

    f = fmu_runner.FmpyFMU(path, "p")
    f.fmu.enterInitializationMode(startTime=0.0)
    f.set("z_command_m", TAP_Z_M)
    f.set("x_command_m", EDGE_X_M)
    f.set("y_command_m", Y_M)
    exposed = _exposed()
    for name, v in values.items():
        kind = EXPOSED[exposed[name][1].kind]
        setter = {"Float64": f.fmu.setFloat64, "Int32": f.fmu.setInt32,
                  "String": f.fmu.setString}[kind]
        setter([f.vr[name]], [v])
    f.fmu.exitInitializationMode()
    rows = []
    for k in range(TICKS):
        f.set("z_command_m", _z(k))
        f.fmu.doStep(k * period_s, period_s)
        rows.append(f.get(*SIGNALS))
    state = f.fmu.getFMUState()
    rows.append((len(f.fmu.serializeFMUState(state)) - STATE_HEADER_BYTES) // 8)
    f.fmu.freeFMUState(state)
    f.fmu.terminate()
    f.fmu.freeInstance()
    return rows


def test_the_fmu_parameters_are_the_tables_rows_under_their_names_and_units(fmus):
    """Each number, integer and choice of the probe's table (but free_amplitude, which the
    drive input sets, and mode: the FMU runs the fast mode) and of the stage servo's (after
    stage.) is a plant FMU parameter of its type, named and united as in the table (which is
    Plant's probe= or stage= key and the MJCF attribute), starting at the MJCF's value, or
    where the MJCF leaves the row out at 0 or the first choice (the plugin's default)."""
    from fmpy import read_model_description

    md = read_model_description(str(fmus["plant", "3.0"]))
    params = {v.name: v for v in md.modelVariables if v.causality == "parameter"}
    exposed = _exposed()
    assert set(params) == set(exposed) | {"sample"}
    for name, (prefix, row) in exposed.items():
        v, key = params[name], name[len(prefix):]
        assert v.type == EXPOSED[row.kind], name
        assert (v.unit or "") == row.unit.decode(), name
        model = _defaults(prefix)
        if row.kind == _native.PARAM_CHOICE:
            assert v.start == model.get(key, row.choices.decode().split()[0]), name
        else:
            assert float(v.start) == float(model.get(key, 0.0)), name


def _other(name: str, prefix: str, row):
    key = name[len(prefix):]
    model = _defaults(prefix)
    if row.kind == _native.PARAM_CHOICE:
        choices = row.choices.decode().split()
        return next(c for c in choices if c != model.get(key, choices[0])), {}, {}
    if name in CHANGED:
        return (*CHANGED[name], {})[:3]
    value = 1.25 * float(model[key])
    return (round(value) if row.kind == _native.PARAM_INTEGER else value), {}, {}


@pytest.mark.parametrize("name", sorted(_exposed()))
def test_every_fmu_parameter_reaches_the_plugin_as_plants_does(fmus, name):
    """The row set to another value through the FMU and through Plant's probe= or stage=
    key gives the same tapping trajectory bit for bit, and one that the model's value does
    not give: the value reached the plugin in both, under the one name."""
    prefix, row = _exposed()[name]
    value, others, base = _other(name, prefix, row)
    period = value if name == "servo_period" else 2e-4
    changed = _plant_run({name: value, **others}, period)
    assert changed != _plant_run(base, 2e-4), f"{name} = {value} changes nothing here"
    assert _fmu_run(fmus["plant", "3.0"], {name: value, **others}, period) == changed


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
