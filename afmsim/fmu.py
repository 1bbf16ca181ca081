"""Co-simulation FMUs of the plant and of the z controller (FMI 3.0 and FMI 2.0).

The package build compiles one library per model (``fmu/`` in the source tree:
the FMI 2.0 and 3.0 layers over the plant or the controller). This module packs
them into self-contained FMUs: the library, libmujoco and the plugin library
(RUNPATH ``$ORIGIN``) in ``binaries/``, the MJCF (and the controller's defaults) in
``resources/``, and a modelDescription.xml written from the library's own variable
table, with the start values read from a fresh instance of the model.

    afmsim fmu build --out fmus/
"""

from __future__ import annotations

import ctypes
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from xml.sax.saxutils import quoteattr

MODELS = ("plant", "controller")
FMI_VERSIONS = ("3.0", "2.0")
#: binaries/ folder of each FMI version (FMPy's FMI 2.0 loader looks only in linux64)
PLATFORM = {"3.0": "x86_64-linux", "2.0": "linux64"}
_TYPES = ("Float64", "Int32", "Boolean", "String")
_CAUSALITY = ("independent", "parameter", "input", "output")
#: SI units of the variables, as exponents of the base units
UNITS = {
    "m": {"m": 1}, "s": {"s": 1}, "rad": {"rad": 1}, "N": {"kg": 1, "m": 1, "s": -2},
    "J": {"kg": 1, "m": 2, "s": -2}, "m/s": {"m": 1, "s": -1}, "Hz": {"s": -1},
    "Pa": {"kg": 1, "m": -1, "s": -2}, "N/m": {"kg": 1, "s": -2}, "K": {"K": 1},
    "Pa s": {"kg": 1, "m": -1, "s": -1}, "1/s": {"s": -1}, "J/m^2": {"kg": 1, "s": -2},
    "1/m": {"m": -1}, "N/(m s)": {"kg": 1, "s": -3},
    # FMI's base-unit exponents are integers: a noise density's sqrt(Hz) has none
    "m/sqrt(Hz)": None,
}


class FMUBuildError(RuntimeError):
    """The FMU binaries are missing or a model could not be instantiated."""


@dataclass(frozen=True)
class Variable:
    """One variable of an FMU, with its start value as text (None for outputs)."""

    vr: int
    name: str
    type: str         # Float64, Int32, Boolean, String
    causality: str    # independent, parameter, input, output
    unit: str
    description: str
    start: str | None = None
    min: float | None = None
    max: float | None = None


@dataclass(frozen=True)
class ModelInfo:
    identifier: str
    token: str
    description: str
    variables: tuple[Variable, ...]
    default_experiment: tuple[float, float, float]  # start, stop, step (s)
    variable_step: bool = True  # False: every communication step is the default step


class _CVar(ctypes.Structure):
    _fields_ = [("vr", ctypes.c_uint), ("name", ctypes.c_char_p), ("type", ctypes.c_int),
                ("causality", ctypes.c_int), ("unit", ctypes.c_char_p),
                ("description", ctypes.c_char_p)]


_LOG = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p)


def binaries_dir() -> Path:
    """Folder of the compiled FMU libraries ($AFMSIM_FMU_BINARIES, or the package's)."""
    env = os.environ.get("AFMSIM_FMU_BINARIES")
    path = Path(env) if env else Path(__file__).with_name("fmu_binaries")
    if not (path / "afmsim_plant.so").is_file():
        raise FMUBuildError(f"FMU binaries not found in {path}; build and install the package "
                            "with 'pip install .'")
    return path


def _library(model: str) -> ctypes.CDLL:
    if model not in MODELS:
        raise ValueError(f"model {model!r} is not one of {', '.join(MODELS)}")
    if model == "plant":
        # its plugin dependency resolves to the package's copy (same SONAME)
        from afmsim import _native

        _native.load_plugin()
    lib = ctypes.CDLL(str(binaries_dir() / f"afmsim_{model}.so"))
    for name in ("afm_model_identifier", "afm_model_token", "afm_model_description"):
        getattr(lib, name).restype = ctypes.c_char_p
    lib.afm_model_nvars.restype = ctypes.c_int
    lib.afm_model_variable_step.restype = ctypes.c_int
    lib.afm_model_vars.restype = ctypes.POINTER(_CVar)
    lib.afm_model_new.restype = ctypes.c_void_p
    lib.afm_model_new.argtypes = [ctypes.c_char_p, _LOG, ctypes.c_void_p]
    lib.afm_model_free.argtypes = [ctypes.c_void_p]
    for t, ct in (("float64", ctypes.c_double), ("int32", ctypes.c_int),
                  ("boolean", ctypes.c_int), ("string", ctypes.c_char_p)):
        fn = getattr(lib, f"afm_model_get_{t}")
        fn.argtypes = [ctypes.c_void_p, ctypes.c_uint, ctypes.POINTER(ct)]
    lib.afm_model_range.argtypes = [ctypes.c_void_p, ctypes.c_uint,
                                    ctypes.POINTER(ctypes.c_double),
                                    ctypes.POINTER(ctypes.c_double)]
    lib.afm_model_default_experiment.argtypes = [ctypes.POINTER(ctypes.c_double)] * 3
    return lib


def model_info(model: str, resources: Path) -> ModelInfo:
    """The variable table of a model, with the start values of a fresh instance made
    from the given resources folder."""
    lib = _library(model)
    messages: list[str] = []

    @_LOG
    def log(env, status, category, message):
        messages.append(message.decode(errors="replace"))

    inst = lib.afm_model_new(str(resources).encode(), log, None)
    if not inst:
        raise FMUBuildError(f"cannot instantiate the {model} model: " + "; ".join(messages))
    try:
        cvars = lib.afm_model_vars()
        out = []
        for i in range(lib.afm_model_nvars()):
            c = cvars[i]
            typ, caus = _TYPES[c.type], _CAUSALITY[c.causality]
            start = lo = hi = None
            if caus in ("parameter", "input"):
                start = _start(lib, inst, c.vr, typ)
            if typ == "Float64":
                a, b = ctypes.c_double(), ctypes.c_double()
                if lib.afm_model_range(inst, c.vr, ctypes.byref(a), ctypes.byref(b)) == 0:
                    lo, hi = a.value, b.value
            out.append(Variable(c.vr, c.name.decode(), typ, caus, c.unit.decode(),
                                c.description.decode(), start, lo, hi))
    finally:
        lib.afm_model_free(inst)
    exp = [ctypes.c_double() for _ in range(3)]
    lib.afm_model_default_experiment(*(ctypes.byref(x) for x in exp))
    return ModelInfo(lib.afm_model_identifier().decode(), lib.afm_model_token().decode(),
                     lib.afm_model_description().decode(), tuple(out),
                     tuple(x.value for x in exp), bool(lib.afm_model_variable_step()))


def _start(lib, inst, vr: int, typ: str) -> str:
    if typ == "Float64":
        x = ctypes.c_double()
        lib.afm_model_get_float64(inst, vr, ctypes.byref(x))
        return repr(x.value)
    if typ == "Int32":
        i = ctypes.c_int()
        lib.afm_model_get_int32(inst, vr, ctypes.byref(i))
        return str(i.value)
    if typ == "Boolean":
        i = ctypes.c_int()
        lib.afm_model_get_boolean(inst, vr, ctypes.byref(i))
        return "true" if i.value else "false"
    s = ctypes.c_char_p()
    lib.afm_model_get_string(inst, vr, ctypes.byref(s))
    return s.value.decode()


# ---------------------------------------------------------------- resources

def controller_defaults() -> dict[str, str]:
    """The controller FMU's defaults: the PI + RC afmsim designs for the default plant
    and scan (afmsim.design.design_for_scan) at the default scan's operating point. The
    add-on starts off (rc_enabled false): switch it on after engage, as afmsim.scan."""
    from afmsim.design import design_for_scan
    from afmsim.plant import Plant
    from afmsim.raster import ScanConfig, operating_point

    plant = Plant()
    cfg = ScanConfig()
    n, a_set, z0 = operating_point(plant, cfg)
    d = design_for_scan(plant, cfg)
    lo, hi = plant.travel_m["stage_z"]

    def sos(f) -> str:
        return "; ".join(" ".join(repr(float(x)) for x in row) for row in f.sos())

    return {
        "amplitude_m": repr(a_set), "rc_enabled": "false", "setpoint_m": repr(a_set),
        "z_offset_m": repr(z0), "z_min_m": repr(lo), "z_max_m": repr(hi),
        "kp": repr(float(d.kp)), "ki_per_s": repr(float(d.ki)),
        "servo_period_s": repr(plant.servo_period_s), "rc_period": str(n),
        "rc_nq": str(d.nq), "rc_nb": str(d.nb), "q_sos": sos(d.q), "b_sos": sos(d.b),
    }


def _write_resources(model: str, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if model == "plant":
        from afmsim.plant import default_model_path

        src = default_model_path().parent
        for name in ("afm.xml", "grating_3um.bin"):
            shutil.copyfile(src / name, folder / name)
    else:
        lines = ["# afmsim controller FMU defaults (written by afmsim.fmu; one 'name value'",
                 "# per line): the design for the default plant and scan"]
        lines += [f"{k} {v}" for k, v in controller_defaults().items()]
        (folder / "controller.txt").write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- modelDescription

def _num(x: float) -> str:
    return repr(float(x))


def _units_xml(info: ModelInfo) -> list[str]:
    used = sorted({v.unit for v in info.variables if v.unit})
    out = ["  <UnitDefinitions>"]
    for u in used:
        if UNITS[u] is None:
            out.append(f"    <Unit name={quoteattr(u)}/>")
            continue
        base = " ".join(f'{k}="{e}"' for k, e in UNITS[u].items())
        out.append(f"    <Unit name={quoteattr(u)}><BaseUnit {base}/></Unit>")
    out.append("  </UnitDefinitions>")
    return out


def _head(info: ModelInfo, fmi: str) -> list[str]:
    token = "instantiationToken" if fmi == "3.0" else "guid"
    extra = '' if fmi == "3.0" else ' numberOfEventIndicators="0"'
    state = "FMUState" if fmi == "3.0" else "FMUstate"
    cs_extra = (' hasEventMode="false" providesIntermediateUpdate="false"'
                if fmi == "3.0" else "")
    start, stop, step = info.default_experiment
    return [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="{fmi}" modelName={quoteattr(info.identifier)}'
        f' description={quoteattr(info.description)}'
        f' generationTool={quoteattr("afmsim " + version("afmsim"))}'
        f' {token}={quoteattr(info.token)} variableNamingConvention="flat"{extra}>',
        f'  <CoSimulation modelIdentifier={quoteattr(info.identifier)}'
        f' canHandleVariableCommunicationStepSize="{str(info.variable_step).lower()}"'
        f' canGetAndSet{state}="true" canSerialize{state}="true"{cs_extra}/>',
        *_units_xml(info),
        "  <LogCategories>",
        '    <Category name="logStatusError" description="errors"/>',
        '    <Category name="logStatusWarning" description="warnings (MuJoCo\'s included)"/>',
        "  </LogCategories>",
        f'  <DefaultExperiment startTime="{_num(start)}" stopTime="{_num(stop)}"'
        f' stepSize="{_num(step)}"/>',
    ]


def _variability(v: Variable) -> str:
    if v.causality == "parameter":
        return "fixed"
    return "continuous" if v.type == "Float64" else "discrete"


def _attrs(v: Variable) -> str:
    a = ""
    if v.unit:
        a += f" unit={quoteattr(v.unit)}"
    if v.min is not None:
        a += f' min="{_num(v.min)}" max="{_num(v.max)}"'
    return a


def model_description(info: ModelInfo, fmi: str) -> str:
    """modelDescription.xml of an FMI 3.0 or 2.0 co-simulation FMU."""
    if fmi not in FMI_VERSIONS:
        raise ValueError(f"FMI version {fmi!r} is not one of {', '.join(FMI_VERSIONS)}")
    out = _head(info, fmi)
    out.append("  <ModelVariables>")
    outputs: list[int] = []
    index = 0
    for v in info.variables:
        if fmi == "2.0" and v.causality == "independent":
            continue  # optional in FMI 2.0
        index += 1
        common = (f"name={quoteattr(v.name)} valueReference=\"{v.vr}\""
                  f" causality=\"{v.causality}\" variability=\"{_variability(v)}\""
                  f" description={quoteattr(v.description)}")
        if v.causality == "output":
            outputs.append(v.vr if fmi == "3.0" else index)
        if fmi == "3.0":
            if v.type == "String":
                out.append(f"    <String {common}><Start value={quoteattr(v.start)}/></String>")
            else:
                start = f" start={quoteattr(v.start)}" if v.start is not None else ""
                attrs = _attrs(v) if v.type == "Float64" else ""
                out.append(f"    <{v.type} {common}{start}{attrs}/>")
        else:
            t2 = {"Float64": "Real", "Int32": "Integer", "Boolean": "Boolean",
                  "String": "String"}[v.type]
            start = f" start={quoteattr(v.start)}" if v.start is not None else ""
            attrs = _attrs(v) if v.type == "Float64" else ""
            out.append(f"    <ScalarVariable {common}>")
            out.append(f"      <{t2}{start}{attrs}/>")
            out.append("    </ScalarVariable>")
    out.append("  </ModelVariables>")
    out.append("  <ModelStructure>")
    if fmi == "3.0":
        out += [f'    <Output valueReference="{vr}"/>' for vr in outputs]
        out += [f'    <InitialUnknown valueReference="{vr}"/>' for vr in outputs]
    else:
        out.append("    <Outputs>")
        # no direct feedthrough: outputs change only in doStep
        out += [f'      <Unknown index="{i}" dependencies=""/>' for i in outputs]
        out.append("    </Outputs>")
        out.append("    <InitialUnknowns>")
        out += [f'      <Unknown index="{i}"/>' for i in outputs]
        out.append("    </InitialUnknowns>")
    out.append("  </ModelStructure>")
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------- packing

def _libmujoco() -> Path:
    import mujoco

    libs = sorted(Path(mujoco.__file__).parent.glob("libmujoco.so.*"))
    if not libs:
        raise FMUBuildError("libmujoco.so.* not found in the mujoco package")
    return libs[-1]


def fmu_name(model: str, fmi: str) -> str:
    return f"afmsim_{model}_fmi{fmi[0]}.fmu"


def build_fmu(model: str, fmi: str, out_dir: str | Path) -> Path:
    """Build one FMU (model: plant or controller; fmi: 3.0 or 2.0); returns its path."""
    if fmi not in FMI_VERSIONS:
        raise ValueError(f"FMI version {fmi!r} is not one of {', '.join(FMI_VERSIONS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = binaries_dir()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        _write_resources(model, root / "resources")
        info = model_info(model, root / "resources")
        bins = root / "binaries" / PLATFORM[fmi]
        bins.mkdir(parents=True)
        shutil.copyfile(src / f"afmsim_{model}.so", bins / f"{info.identifier}.so")
        if model == "plant":
            from afmsim import _native

            shutil.copyfile(src / _native.plugin_soname(), bins / _native.plugin_soname())
            lib = _libmujoco()
            shutil.copyfile(lib, bins / lib.name)
        (root / "modelDescription.xml").write_text(model_description(info, fmi))
        path = out / fmu_name(model, fmi)
        part = path.with_suffix(".fmu.part")
        # fixed order and times: the same inputs give the same archive
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            for f in sorted(p for p in root.rglob("*") if p.is_file()):
                zi = zipfile.ZipInfo(f.relative_to(root).as_posix(), (1980, 1, 1, 0, 0, 0))
                zi.compress_type = zipfile.ZIP_DEFLATED
                zi.external_attr = 0o755 << 16 if f.suffix == ".so" or ".so." in f.name \
                    else 0o644 << 16
                z.writestr(zi, f.read_bytes())
        part.replace(path)
    return path


def build_all(out_dir: str | Path, models=MODELS, fmi_versions=FMI_VERSIONS,
              progress=None) -> list[Path]:
    """Build every requested FMU into out_dir; returns their paths."""
    paths = []
    for model in models:
        for fmi in fmi_versions:
            paths.append(build_fmu(model, fmi, out_dir))
            if progress:
                progress(paths[-1])
    return paths


# ---------------------------------------------------------------- the loop as a system

SSP_NAME = "afmsim_closed_loop.ssp"
#: the closed loop's connections: (from component, its output, to component, its input)
SSP_CONNECTIONS = (("plant", "lockin_amplitude_m", "controller", "amplitude_m"),
                   ("controller", "z_command_m", "plant", "z_command_m"))
_SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
_SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"


def _servo_period_s() -> float:
    """The closed loop's communication step: the plant FMU's servo period, the built-in
    model's (its MJCF)."""
    from afmsim.plant import probe_defaults

    return float(probe_defaults()["servo_period"])


def system_description(fmus: dict[str, Path], step_s: float, stop_s: float) -> str:
    """SystemStructure.ssd (SSP 1.0) of the closed loop: a Component per FMU (fmus:
    {"plant": path, "controller": path}, FMI 2.0) with the connected inputs and every
    output as connectors, and SSP_CONNECTIONS between them."""
    import xml.etree.ElementTree as ET

    from fmpy import read_model_description

    ET.register_namespace("ssc", _SSC)
    ET.register_namespace("ssd", _SSD)
    root = ET.Element(f"{{{_SSD}}}SystemStructureDescription", version="1.0",
                      name="afmsim_closed_loop")
    system = ET.SubElement(root, f"{{{_SSD}}}System", name="closed_loop",
                           description="afmsim: the z controller FMU on the plant FMU")
    elements = ET.SubElement(system, f"{{{_SSD}}}Elements")
    inputs = {(c[2], c[3]) for c in SSP_CONNECTIONS}
    for name in ("controller", "plant"):
        md = read_model_description(str(fmus[name]), validate=False)
        comp = ET.SubElement(elements, f"{{{_SSD}}}Component", name=name,
                             source=f"resources/{Path(fmus[name]).name}",
                             type="application/x-fmu-sharedlibrary")
        conns = ET.SubElement(comp, f"{{{_SSD}}}Connectors")
        for v in md.modelVariables:
            # an input that is not connected is left out: FMPy's master would set it
            # to 0 each step; it keeps its start value instead
            if v.type == "Real" and (v.causality == "output"
                                     or (v.causality == "input" and (name, v.name) in inputs)):
                c = ET.SubElement(conns, f"{{{_SSD}}}Connector", name=v.name,
                                  kind=v.causality)
                ET.SubElement(c, f"{{{_SSC}}}Real")
    connections = ET.SubElement(system, f"{{{_SSD}}}Connections")
    for a, ac, b, bc in SSP_CONNECTIONS:
        ET.SubElement(connections, f"{{{_SSD}}}Connection", startElement=a, startConnector=ac,
                      endElement=b, endConnector=bc)
    ET.SubElement(root, f"{{{_SSD}}}DefaultExperiment", startTime="0", stopTime=repr(stop_s))
    ET.indent(root)
    return ("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n"
            + ET.tostring(root, encoding="unicode") + "\n")


def build_ssp(out_dir: str | Path, fmus: dict[str, Path] | None = None,
              stop_s: float = 1.0) -> Path:
    """The closed loop as an SSP archive (SSP_NAME in out_dir): SystemStructure.ssd and
    the FMI 2.0 plant and controller FMUs (built into out_dir unless given) as its
    resources, with the FMUs' default parameters; FMPy's fmpy.ssp.simulation.simulate_ssp
    runs it. Returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if fmus is None:
        fmus = {m: build_fmu(m, "2.0", out) for m in ("plant", "controller")}
    ssd = system_description(fmus, _servo_period_s(), stop_s)
    path = out / SSP_NAME
    part = path.with_suffix(".ssp.part")
    with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
        entries = [("SystemStructure.ssd", ssd.encode())]
        entries += [(f"resources/{Path(fmus[m]).name}", Path(fmus[m]).read_bytes())
                    for m in ("controller", "plant")]
        for name, data in entries:  # fixed order and times: a reproducible archive
            zi = zipfile.ZipInfo(name, (1980, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_DEFLATED
            zi.external_attr = 0o644 << 16
            z.writestr(zi, data)
    part.replace(path)
    return path


CONTAINER_NAME = "afmsim_closed_loop.fmu"
#: the plant's and the controller's outputs the container exposes (FMU, variable)
CONTAINER_OUTPUTS = (("plant", "stage_z_m"), ("plant", "lockin_amplitude_m"),
                     ("plant", "lockin_phase_rad"),
                     ("plant", "mean_force_n"), ("plant", "peak_force_n"),
                     ("controller", "z_command_m"), ("controller", "error_m"))


def build_container(out_dir: str | Path, fmus: dict[str, Path] | None = None) -> Path:
    """The closed loop as one FMI 2.0 co-simulation FMU (CONTAINER_NAME in out_dir):
    fmu-manipulation-toolbox's container (extra afmsim[container]) holding the FMI 2.0
    controller and plant FMUs (built into out_dir unless given), linked as in
    SSP_CONNECTIONS, stepped together at the servo period (both on the values of the
    previous step, as FMPy's SSP master), exposing CONTAINER_OUTPUTS (named
    plant.NAME, controller.NAME) and the controller's rc_enabled as an input."""
    import json
    import logging

    try:
        from fmu_manipulation_toolbox.assembly import Assembly
    except ImportError:
        raise FMUBuildError("the container FMU needs fmu-manipulation-toolbox: pip install "
                            "'afmsim[container]'") from None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if fmus is None:
        fmus = {m: build_fmu(m, "2.0", out) for m in ("plant", "controller")}
    names = {m: Path(fmus[m]).name for m in ("plant", "controller")}
    desc = {
        "name": CONTAINER_NAME, "step_size": _servo_period_s(), "mt": False, "sequential": False,
        "auto_link": False, "auto_input": False, "auto_output": False,
        "fmu": [names["controller"], names["plant"]],
        "link": [[names[a], ac, names[b], bc] for a, ac, b, bc in SSP_CONNECTIONS],
        "output": [[names[m], v, f"{m}.{v}"] for m, v in CONTAINER_OUTPUTS],
        "input": [["controller.rc_enabled", names["controller"], "rc_enabled"]],
    }
    log = logging.getLogger("fmu_manipulation_toolbox")
    level = log.level
    # its notes on the ports left out (the plant's scanner and drive inputs keep their
    # start values; it logs each as an error) are not ours to print; a failed build
    # raises
    log.setLevel(logging.CRITICAL)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            for m in ("plant", "controller"):
                shutil.copyfile(fmus[m], root / names[m])
            (root / "container.json").write_text(json.dumps(desc, indent=2))
            try:
                Assembly("container.json", fmu_directory=root).make_fmu(fmi_version=2)
            except Exception as e:  # its own error classes, and OSError
                raise FMUBuildError(f"fmu-manipulation-toolbox could not build the container "
                                    f"FMU: {e}") from None
            path = out / CONTAINER_NAME
            shutil.copyfile(root / CONTAINER_NAME, path)
    finally:
        log.setLevel(level)
    return path
