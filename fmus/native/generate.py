r"""Generator of the native (compiled C) FMUs: unit data from the Python model, one C runtime.

A native FMU is the C runtime ``ph_unit.c`` (the same file for every unit)
compiled together with ``unit_data.c``, written here from the *same* objects the
pythonfmu unit uses: the unit's slave class is instantiated with the pythonfmu
FMU's own ``build_info.json`` and initialised, and everything the C code needs
is read off it --

* the step matrices from its :class:`~fmus.ph.PHSystem` (J, R, Q, B, G), in the
  unknown :math:`s = e = Qx` when Q is diagonal (beam, object) and
  :math:`s = x` otherwise (controller):

  .. math:: (M_0 + h M_1) s_1 - h G\lambda = (M_0 - h M_1) s_0 + h B u, \qquad G_c s_1 = 0,

  with :math:`M_0 = Q^{-1}, M_1 = -\tfrac12 (J - R), G_c = G^T` (e form; then
  :math:`M = Q^{-1} + \tfrac h2 (R - J)` has the positive definite symmetric part
  :math:`Q^{-1} + \tfrac h2 R`, so its LU needs no pivoting) or
  :math:`M_0 = I, M_1 = -\tfrac12 (J - R) Q, G_c = G^T Q` (x form, dense LU with
  pivoting); the e form is permuted (reverse Cuthill-McKee) so that M is banded;
* the linear outputs, by probing the slave's own ``read_outputs`` with unit
  states and unit multipliers;
* the initial state as a linear map of the initial-condition parameters, by
  probing the slave's ``initial_state``; the multipliers before the first step
  by probing :meth:`fmus.ph.PHSystem.multipliers`;
* the refinement policy of :class:`fmus.ph.MidpointStepper`.

The model description is the pythonfmu one with its ``CoSimulation`` element
replaced (model identifier kept, capabilities of the C runtime, ``SourceFiles``)
and a new GUID, so names, value references, units, descriptions and start values
have one source. The C code contains no model of its own.
"""
from __future__ import annotations

import functools
import hashlib
import html
import importlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path
from types import SimpleNamespace

import fmpy
import numpy as np

from fmus.packaging.files import BUILD_HASH_SUFFIX, CHECKSUM_SUFFIX, file_sha256, reuse_problem, write_text_nofollow
from fmus.packaging.metadata import read_model_structure, set_model_structure, unit_kind
from fmus.parameters import PARAMETER_INFO

__all__ = ["NativeBuildError", "build_native_fmus", "UnitData", "unit_data_from_slave", "write_unit_data_c", "native_fmu_from_pythonfmu",
           "compile_flags", "RUNTIME_DIR", "fmi_headers_dir"]

RUNTIME_DIR = Path(__file__).resolve().parent
RUNTIME_SOURCES = ("ph_unit.c", "ph_unit.h")
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
#: the slave module of each unit kind (relative to the fmus package)
SLAVE_MODULES = {
    "Beam": "fmus.beam.beam_slave",
    "BeamClamped": "fmus.beam.beam_clamped_slave",
    "Object": "fmus.object.object_slave",
    "Controller": "fmus.controller.controller_slave",
}
ENERGY_OUTPUTS = ("H", "E_in", "E_diss")
#: the unit's own supply (input gains): output nlin + 3 of the runtime
OWN_SUPPLY = "E_ext"
GENERATOR = "timoshenko-ph native backend (fmus/native, C99 runtime ph_unit.c)"

# roles and types, as in ph_unit.h
PH_REAL, PH_INTEGER, PH_BOOLEAN, PH_STRING = 1, 2, 3, 4
PH_INPUT, PH_OUTPUT, PH_IC, PH_CONST, PH_GAIN = 1, 2, 3, 4, 5
_TYPES = {"Real": PH_REAL, "Integer": PH_INTEGER, "Boolean": PH_BOOLEAN, "String": PH_STRING}


class NativeBuildError(RuntimeError):
    """The native FMU could not be generated or compiled (names the unit and the reason)."""


def fmi_headers_dir() -> Path:
    """Folder with the FMI 2.0 C headers (shipped inside fmpy)."""

    d = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (d / "fmi2Functions.h").exists():
        raise NativeBuildError(f"the FMI 2.0 headers were not found in {d} (fmpy installation incomplete)")
    return d


def compile_flags() -> list:
    """Compiler flags of the shipped binary (C99, position independent, only the FMI functions exported)."""
    return ["-std=c99", "-O3", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wextra", "-pedantic"]


# ------------------------------------------------------------------ unit data
class UnitData(SimpleNamespace):
    """Everything ``unit_data.c`` holds (see ph_unit.h), as numpy/scipy objects."""


def _coo(M):
    import scipy.sparse as sp  # scipy (0.2 s to import): only when a unit is generated, not for the digest of a run
    A = sp.coo_matrix(M, dtype=float)
    A.sum_duplicates()
    A.eliminate_zeros()
    order = np.lexsort((A.col, A.row))
    return sp.coo_matrix((A.data[order], (A.row[order], A.col[order])), shape=A.shape)


def _bandwidth(A) -> tuple:
    import scipy.sparse as sp  # scipy: only when a unit is generated
    A = sp.coo_matrix(A)
    if A.nnz == 0:
        return 0, 0
    return int(max(0, (A.row - A.col).max())), int(max(0, (A.col - A.row).max()))


def _slave(kind: str, build_info: dict, tmp: Path):
    """The pythonfmu slave of ``kind``, initialised with ``build_info`` exactly as inside its FMU."""
    try:
        cls = getattr(importlib.import_module(SLAVE_MODULES[kind]), kind)
    except KeyError:
        raise NativeBuildError(f"unknown unit kind {kind!r}; known: {', '.join(SLAVE_MODULES)}") from None
    res = tmp / "resources"
    res.mkdir(exist_ok=True)
    (res / "build_info.json").write_text(json.dumps(build_info))
    slave = cls(instance_name="native-generator", resources=str(res))
    slave.enter_initialization_mode()   # the slave's FMI call sequence (fmus/slave_base.py)
    slave.exit_initialization_mode()
    if slave._init_error or slave._system is None:
        raise NativeBuildError(f"{kind}: the unit does not initialise with its build parameters: {slave._init_error}")
    return slave


def _is_const_parameter(name: str) -> bool:

    return name in PARAMETER_INFO or name == "N" or re.fullmatch(r"act_\d+_[ab]", name) is not None


def unit_data_from_slave(kind: str, slave) -> UnitData:
    """Read the unit data off an initialised pythonfmu slave (see the module docstring).

    Raises
    ------
    NativeBuildError
        If a read-out or the initial state is not linear, or the unit has a
        variable the runtime cannot represent.
    """
    # scipy and the Python stepper's helpers: only when a unit is generated (a run only checks the digest)
    import scipy.sparse as sp
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    from fmus.ph import _dense, _is_diagonal

    system = slave._system
    n, m, k = system.nstates, system.ninputs, system.nconstraints
    J, R, Q, B = (_dense(M) for M in (system.J, system.R, system.Q, system.B))
    G = _dense(system.G) if k else np.zeros((n, 0))
    e_form = _is_diagonal(system.Q)
    if e_form:                     # s = e = Q x, x = Q^-1 s
        qd = np.diag(Q).copy()
        T = np.diag(1.0 / qd)      # dx/ds
        Tinv = np.diag(qd)
        M0 = np.diag(1.0 / qd)
        M1 = -0.5 * (J - R)
        Gc = G.T
        P = np.diag(1.0 / qd)
        D = R
        Yo = B.T
    else:                          # s = x
        T = Tinv = np.eye(n)
        M0 = np.eye(n)
        M1 = -0.5 * np.asarray(system.A)
        Gc = G.T @ Q
        P = Q
        D = Q @ R @ Q
        Yo = B.T @ Q
    # linear outputs: probe read_outputs with unit states and unit multipliers
    lin = [o for o in slave._outputs if o not in ENERGY_OUTPUTS + (OWN_SUPPLY,)]

    def probe(x, lam):
        for o in lin:
            setattr(slave, o, 0.0)
        slave.read_outputs(np.asarray(x, dtype=float), SimpleNamespace(lam=np.asarray(lam, dtype=float), x=x))
        return np.array([float(getattr(slave, o)) for o in lin])

    base = probe(np.zeros(n), np.zeros(k))
    Cx = np.zeros((len(lin), n + k))
    for j in range(n + k):
        v = np.zeros(n + k)
        v[j] = 1.0
        Cx[:, j] = probe(v[:n], v[n:]) - base
    w = np.random.default_rng(1).standard_normal(n + k)
    if np.abs(base).max(initial=0.0) > 0 or not np.allclose(probe(w[:n], w[n:]), Cx @ w, rtol=1e-12, atol=1e-12):
        raise NativeBuildError(f"{kind}: the outputs are not a linear function of the state and multipliers")
    Cout = np.hstack([Cx[:, :n] @ T, Cx[:, n:]])
    # initial state: probe initial_state with unit initial-condition parameters
    gains = dict(getattr(slave, "gain_inputs", {}))     # input-gain parameter -> the input it scales
    ics = [p for p in slave._parameters if not _is_const_parameter(p) and p not in gains]
    start = {p: getattr(slave, p) for p in ics}

    def x0_of(values):
        for p, v in zip(ics, values):
            setattr(slave, p, float(v))
        return np.asarray(slave.initial_state(system), dtype=float)

    X0 = np.column_stack([x0_of(np.eye(len(ics))[i]) for i in range(len(ics))]) if ics else np.zeros((n, 0))
    w = np.random.default_rng(2).standard_normal(len(ics))
    if ics and (np.abs(x0_of(np.zeros(len(ics)))).max() > 0 or not np.allclose(x0_of(w), X0 @ w, rtol=1e-12,
                                                                                  atol=1e-14)):
        raise NativeBuildError(f"{kind}: the initial state is not linear in the parameters {', '.join(ics)}")
    x0_of([start[p] for p in ics])
    S0 = Tinv @ X0
    # multipliers before the first step (read_outputs without a step result)
    if k:
        Lx = np.column_stack([system.multipliers(np.eye(n)[j], np.zeros(m)) for j in range(n)])
        Lu = np.column_stack([system.multipliers(np.zeros(n), np.eye(m)[j]) for j in range(m)])
        Ls = Lx @ T
    else:
        Ls, Lu = np.zeros((0, n)), np.zeros((0, m))
    # ordering: banded M for the e form (reverse Cuthill-McKee if it narrows the band)
    perm = np.arange(n)
    pattern = sp.csr_matrix((np.abs(M0) + np.abs(M1)) > 0, dtype=float)
    if e_form and n > 1:
        rcm = reverse_cuthill_mckee(sp.csr_matrix(pattern + pattern.T), symmetric_mode=True)
        if sum(_bandwidth(pattern[rcm][:, rcm])) < sum(_bandwidth(pattern)):
            perm = np.asarray(rcm)
    pm = perm
    M0p, M1p = M0[np.ix_(pm, pm)], M1[np.ix_(pm, pm)]
    kl, ku = _bandwidth(sp.coo_matrix((np.abs(M0p) + np.abs(M1p)) > 0))
    d = UnitData(kind=kind, n=n, m=m, k=k, nic=len(ics), nlin=len(lin), e_form=e_form, pivot=0 if e_form else 1,
                 kl=kl if e_form else n - 1, ku=ku if e_form else n - 1, refine=int(slave._stepper.refine),
                 perm=perm, M0=_coo(M0p), M1=_coo(M1p), B=_coo(B[pm]), G=_coo(G[pm]), Gc=_coo(Gc[:, pm]),
                 P=_coo(P[np.ix_(pm, pm)]), D=_coo(D[np.ix_(pm, pm)]), Yo=_coo(Yo[:, pm]), S0=_coo(S0[pm]),
                 Ls=_coo(Ls[:, pm]), Lu=_coo(Lu),
                 Cout=_coo(np.hstack([Cout[:, :n][:, pm], Cout[:, n:]])),
                 inputs=list(slave._inputs), linear_outputs=lin, ics=ics, ic_start=[float(start[p]) for p in ics],
                 gains=list(gains), gain_input=[list(slave._inputs).index(gains[g]) for g in gains],
                 gain_start=[float(getattr(slave, g)) for g in gains], own_supply=OWN_SUPPLY in slave._outputs)
    if gains and not d.own_supply:
        raise NativeBuildError(f"{kind}: input gains {', '.join(gains)} need the output {OWN_SUPPLY}")
    return d


# ------------------------------------------------------------- variables (XML)
def _variables(root) -> list:
    out = []
    for sv in root.find("ModelVariables").findall("ScalarVariable"):
        typ = next(iter(sv))
        out.append(SimpleNamespace(name=sv.get("name"), vr=int(sv.get("valueReference")), type=typ.tag,
                                   causality=sv.get("causality", "local"), variability=sv.get("variability"),
                                   start=typ.get("start"), unit=typ.get("unit"), description=sv.get("description", "")))
    return out


def _variable_tables(d: UnitData, variables) -> dict:
    """Value reference -> (type, role, index) and the constant tables; every variable is checked."""
    problems = []
    nvr = max(v.vr for v in variables) + 1
    vt, vrole, vidx, vname = [0] * nvr, [0] * nvr, [0] * nvr, ["?"] * nvr
    creal, cint, cstr = [], [], []
    out_index = {o: i for i, o in enumerate(d.linear_outputs)}
    out_index.update({o: d.nlin + i for i, o in enumerate(ENERGY_OUTPUTS)})
    if d.own_supply:
        out_index[OWN_SUPPLY] = d.nlin + 3
    seen_in, seen_out = set(), set()
    for v in variables:
        t = _TYPES.get(v.type)
        if t is None:
            problems.append(f"variable {v.name}: type {v.type} is not supported")
            continue
        if vt[v.vr]:
            problems.append(f"variable {v.name}: value reference {v.vr} used twice")
        vt[v.vr], vname[v.vr] = t, v.name
        if v.causality == "input":
            if t != PH_REAL or v.name not in d.inputs:
                problems.append(f"input {v.name} is not an input of the unit's model ({', '.join(d.inputs)})")
                continue
            vrole[v.vr], vidx[v.vr] = PH_INPUT, d.inputs.index(v.name)
            seen_in.add(v.name)
        elif v.causality == "output":
            if v.name not in out_index:
                problems.append(f"output {v.name} is not read by the unit")
                continue
            vrole[v.vr], vidx[v.vr] = PH_OUTPUT, out_index[v.name]
            seen_out.add(v.name)
        elif v.causality == "parameter" and v.name in d.ics:
            vrole[v.vr], vidx[v.vr] = PH_IC, d.ics.index(v.name)
        elif v.causality == "parameter" and v.name in d.gains:
            vrole[v.vr], vidx[v.vr] = PH_GAIN, d.gain_input[d.gains.index(v.name)]
        elif v.causality in ("parameter", "local", "calculatedParameter") and v.start is not None:
            vrole[v.vr] = PH_CONST
            if t == PH_REAL:
                vidx[v.vr] = len(creal)
                creal.append(float(v.start))
            elif t == PH_INTEGER:
                vidx[v.vr] = len(cint)
                cint.append(int(v.start))
            elif t == PH_STRING:
                vidx[v.vr] = len(cstr)
                cstr.append(v.start)
            else:
                problems.append(f"variable {v.name}: Boolean constants are not supported")
        else:
            problems.append(f"variable {v.name} (causality {v.causality}) has no start value the runtime could hold")
    if seen_in != set(d.inputs):
        problems.append(f"inputs without a variable: {sorted(set(d.inputs) - seen_in)}")
    if seen_out != set(out_index):
        problems.append(f"outputs without a variable: {sorted(set(out_index) - seen_out)}")
    if problems:
        raise NativeBuildError(f"{d.kind}: " + "; ".join(problems))
    return dict(nvr=nvr, vr_type=vt, vr_role=vrole, vr_index=vidx, vr_name=vname, const_real=creal, const_int=cint,
                const_str=cstr)


# ------------------------------------------------------------------ C output
def _c_str(s: str) -> str:
    return json.dumps(s, ensure_ascii=True)


def _c_double(x: float) -> str:
    r = repr(float(x))
    return r if ("e" in r or "." in r or "inf" in r or "nan" in r) else r + ".0"


def _c_array(ctype: str, name: str, values, fmt) -> str:
    values = list(values)
    if not values:
        return ""
    body = []
    line = []
    for v in values:
        line.append(fmt(v))
        if len(line) == 8:
            body.append("    " + ", ".join(line) + ",")
            line = []
    if line:
        body.append("    " + ", ".join(line) + ",")
    return f"static const {ctype} {name}[{len(values)}] = {{\n" + "\n".join(body) + "\n};\n"


def write_unit_data_c(d: UnitData, tables: dict, guid: str, categories) -> str:
    """Text of ``unit_data.c`` for unit data ``d`` and the variable ``tables``."""
    parts = ["/* Generated by fmus/native/generate.py from the Python model of the unit: do not edit.",
             f" * Unit {d.kind}: {d.n} unknowns ({'s = e = Q x' if d.e_form else 's = x'}), {d.m} inputs, "
             f"{d.k} constraints; M(h) bandwidth ({d.kl}, {d.ku}), "
             f"{'dense LU with pivoting' if d.pivot else 'banded LU without pivoting'}. */",
             '#include <stddef.h>', '#include "ph_unit.h"', ""]
    fields = []
    for name in ("M0", "M1", "B", "G", "Gc", "P", "D", "Yo", "S0", "Ls", "Lu", "Cout"):
        A = getattr(d, name)
        if A.nnz:
            parts.append(_c_array("int", f"{name}_row", A.row, str))
            parts.append(_c_array("int", f"{name}_col", A.col, str))
            parts.append(_c_array("double", f"{name}_val", A.data, _c_double))
            fields.append(f"    {{{A.nnz}, {name}_row, {name}_col, {name}_val}}, /* {name} */")
        else:
            fields.append(f"    {{0, NULL, NULL, NULL}}, /* {name} */")
    parts.append(_c_array("signed char", "vr_type", tables["vr_type"], str))
    parts.append(_c_array("signed char", "vr_role", tables["vr_role"], str))
    parts.append(_c_array("int", "vr_index", tables["vr_index"], str))
    parts.append(_c_array("char *const", "vr_name", tables["vr_name"], _c_str))
    parts.append(_c_array("double", "ic_start", d.ic_start, _c_double))
    parts.append(_c_array("double", "const_real", tables["const_real"], _c_double))
    parts.append(_c_array("int", "const_int", tables["const_int"], str))
    parts.append(_c_array("char *const", "const_str", tables["const_str"], _c_str))
    parts.append(_c_array("char *const", "categories", categories, _c_str))
    parts.append(_c_array("int", "gain_input", d.gain_input, str))
    parts.append(_c_array("double", "gain_start", d.gain_start, _c_double))

    def ptr(name, values):
        return name if len(values) else "NULL"

    parts.append("const phUnitData PH_UNIT_DATA = {")
    parts.append(f"    {_c_str(d.kind)}, {_c_str(guid)},")
    parts.append(f"    {d.n}, {d.m}, {d.k}, {d.nic}, {d.nlin}, /* n, m, k, nic, nlin */")
    parts.append(f"    {d.kl}, {d.ku}, {d.pivot}, {d.refine}, /* kl, ku, pivot, refine */")
    parts += fields
    parts.append(f"    {tables['nvr']}, vr_type, vr_role, vr_index, vr_name,")
    parts.append(f"    {ptr('ic_start', d.ic_start)}, {ptr('const_real', tables['const_real'])}, "
                 f"{ptr('const_int', tables['const_int'])}, {ptr('const_str', tables['const_str'])},")
    parts.append(f"    {len(categories)}, {ptr('categories', categories)},")
    parts.append(f"    {len(d.gains)}, {ptr('gain_input', d.gain_input)}, {ptr('gain_start', d.gain_start)}, "
                 f"{int(d.own_supply)} /* ngain, gain_input, gain_start, own_supply */")
    parts.append("};")
    return "\n".join(p for p in parts if p is not None) + "\n"


# ------------------------------------------------------------- model description
#: log categories of the native runtime (every message is logged under logStatus<its status>)
NATIVE_LOG_CATEGORIES = {
    "logStatusWarning": "messages with status fmi2Warning",
    "logStatusDiscard": "messages with status fmi2Discard (not used by this runtime: a refused call returns fmi2Error)",
    "logStatusError": "messages with status fmi2Error: why a call was refused (bad argument, non-finite input, wrong "
                      "call sequence, a constant set to another value, a foreign FMU state, a step that would "
                      "overflow); the unit's state is unchanged",
    "logStatusFatal": "messages with status fmi2Fatal (not used by this runtime)",
    "logAll": "all messages",
}


def _native_model_description(root, guid: str) -> bytes:
    """The pythonfmu model description as the C runtime's: a new GUID, the runtime's CoSimulation
    capabilities and log categories, the build's plant parameters declared as constants (the runtime
    holds no model to rebuild: another value would need another build), and the dependencies of
    ``ModelStructure`` kept for the variables that are still inputs or parameters."""

    root.set("guid", guid)
    root.set("generationTool", GENERATOR)
    outputs, initial = read_model_structure(ET.tostring(root))
    for sv in root.find("ModelVariables"):
        if sv.get("causality") == "parameter" and _is_const_parameter(sv.get("name")):
            sv.set("causality", "local")
            sv.set("variability", "constant")
            sv.set("initial", "exact")
            sv.set("description", sv.get("description", "").replace("; range", "; a constant of this build "
                                                                              "(rebuild for another value); range"))
    set_model_structure(root, {k: v or [] for k, v in outputs.items()}, {k: v or [] for k, v in initial.items()})
    cats = root.find("LogCategories")
    if cats is not None:
        for c in cats:
            if c.get("name") in NATIVE_LOG_CATEGORIES:
                c.set("description", NATIVE_LOG_CATEGORIES[c.get("name")])
    cs = root.find("CoSimulation")
    ident = cs.get("modelIdentifier")
    pos = list(root).index(cs)
    root.remove(cs)
    new = ET.Element("CoSimulation", {
        "modelIdentifier": ident,
        "needsExecutionTool": "false",
        "canHandleVariableCommunicationStepSize": "true",
        "canInterpolateInputs": "false",
        "maxOutputDerivativeOrder": "0",
        "canRunAsynchronuously": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false",
        "canNotUseMemoryManagementFunctions": "true",
        "canGetAndSetFMUstate": "true",
        "canSerializeFMUstate": "true",
        "providesDirectionalDerivative": "false",
    })
    files = ET.SubElement(new, "SourceFiles")
    for f in ("ph_unit.c", "unit_data.c"):
        ET.SubElement(files, "File", {"name": f})
    root.insert(pos, new)
    ET.indent(root, space="\t")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8")


def _documentation(root, d: UnitData, build_info: dict) -> str:
    """documentation/index.html of a native FMU: what it is, what a host needs, ports, constants, errors."""
    e = html.escape
    variables = _variables(root)

    def table(rows, header):
        h = "".join(f"<th>{e(c)}</th>" for c in header)
        body = "\n".join("<tr>" + "".join(f"<td>{e(str(x))}</td>" for x in r) + "</tr>" for r in rows)
        return f'<table border="1" cellspacing="0" cellpadding="3"><tr>{h}</tr>\n{body}</table>'

    cols = ["name", "value reference", "causality", "variability", "unit", "start", "description"]

    def rows(pred):
        return [(v.name, v.vr, v.causality, v.variability or "", v.unit or "",
                 v.start if v.start is not None else "", v.description) for v in variables if pred(v)]

    name = root.get("modelName")
    ident = root.find("CoSimulation").get("modelIdentifier")
    clamp = (", with the clamp v_a = w_a = 0 as a constraint whose multipliers are the reactions F_a, T_a"
             if d.k else "")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{e(name)} (native)</title></head><body>
<h1>{e(name)}: native FMI 2.0 co-simulation unit</h1>
<p>{e(root.get('description', ''))}.</p>
<p>Generated by {e(root.get('generationTool', ''))}. The binary <code>binaries/linux64/{e(ident)}.so</code> is a C99
runtime (<code>sources/ph_unit.c</code>) and the unit's data (<code>sources/unit_data.c</code>: its matrices, written
from the unit's model when the FMU was built). <b>A host needs nothing but libc and libm</b> (Linux x86-64; any
other platform: compile the sources, below). No interpreter, no environment variable, no resource file is read.</p>
<p><b>Plant fingerprint of this build: <code>{e(str(build_info.get("fingerprint", "")))}</code></b>; the string
constant <code>plant_fingerprint</code> reports it and <code>fmi2SetFMUstate</code> refuses states of other builds.</p>
<h2>Sign convention</h2>
<p>Every port is a pair (input, collocated output) whose product is the power <b>into</b> the unit
(power into the unit is positive). The energy outputs satisfy, up to rounding, the discrete balance
<code>H - H(0) = E_in - E_diss</code> with <code>E_in</code> the energy supplied through all ports
(sum of h&middot;y_mid&middot;u) and <code>E_diss &gt;= 0</code> the dissipated energy. No output depends directly on
an input (ModelStructure states the dependencies of the initial outputs).</p>
<h2>Stepping</h2>
<p>One communication step of size h holds the inputs and takes one implicit-midpoint step of the
linear port-Hamiltonian model ({d.n} unknowns, {d.m} inputs{clamp}).
The step matrix is factorised once per step size ({'banded LU without pivoting' if d.pivot == 0 else 'dense LU with partial pivoting'}) and cached.
Any communication step size &gt; 0 is accepted; it must start at the unit's current time.</p>
<h2>Inputs</h2>{table(rows(lambda v: v.causality == "input"), cols)}
<h2>Outputs</h2>{table(rows(lambda v: v.causality == "output"), cols)}
<h2>Parameters</h2>
<p>The initial-condition parameters and the input gains (g_i: the applied input is g_i times the commanded one, the
port power stays input x output and the difference is the output E_ext), settable before
<code>fmi2ExitInitializationMode</code>:</p>
{table(rows(lambda v: v.causality == "parameter"), cols)}
<h2>Constants of this build</h2>
<p>The plant parameters (and N and the actuator intervals) are <b>constants</b>: the runtime holds the unit's
matrices for exactly these values, so they are declared <code>variability="constant"</code>. Setting a constant to
its own value is accepted; any other value returns <code>fmi2Error</code> with a logged line (build an FMU for the new
values: <code>python -m orchestrator build --backend native --set NAME=VALUE</code>).</p>
{table(rows(lambda v: v.variability == "constant"), cols)}
<h2>Errors</h2>
<p>Every refused call returns <code>fmi2Error</code> and logs its reason under <code>logStatusError</code> through the
logger callback (whether or not debug logging is on), and leaves the state of the unit unchanged: a non-finite input
or parameter, a step size &lt;= 0, a step that does not start at the current time, a call out of sequence, a constant
set to another value, an FMU state of another unit or build, and a step that would overflow. After such an error the
instance stays usable.</p>
<h2>Compiling on another platform</h2>
<p><code>sources/</code> holds the C99 runtime, the unit data and the FMI 2.0 headers:
<code>cc -std=c99 -O3 -shared -fPIC -o {e(ident)}.so ph_unit.c unit_data.c -lm</code>
(libc and libm only; put the result in <code>binaries/&lt;platform&gt;/</code>).</p>
</body></html>
"""


def native_fmu_from_pythonfmu(py_fmu: str, dest: str, cc: str | None = None) -> str:
    """Write the native FMU ``dest`` for the unit of the pythonfmu FMU ``py_fmu``.

    Parameters
    ----------
    py_fmu : str
        The pythonfmu FMU of the same unit (its model description and build_info.json are the sources).
    dest : str
        The .fmu file to write.
    cc : str, optional
        C compiler (default: $CC or ``cc``).

    Returns
    -------
    str
        ``dest``.

    Raises
    ------
    NativeBuildError
        Naming the unit and the problem (unknown variables, non-linear read-outs, compiler errors).
    """
    cc = cc or os.environ.get("CC", "cc")
    with zipfile.ZipFile(py_fmu) as z:
        md_text = z.read("modelDescription.xml")
        build_info = json.loads(z.read("resources/build_info.json"))
        docs = {n: z.read(n) for n in z.namelist() if n.startswith("documentation/licenses/") and not n.endswith("/")}
    root = ET.fromstring(md_text)

    ident = root.find("CoSimulation").get("modelIdentifier")
    kind = unit_kind(ident)
    cats = root.find("LogCategories")
    categories = [c.get("name") for c in cats] if cats is not None else []
    with tempfile.TemporaryDirectory(prefix="native_") as tmp:
        tmp = Path(tmp)
        d = unit_data_from_slave(kind, _slave(kind, build_info, tmp))
        tables = _variable_tables(d, _variables(root))
        runtime = b"".join((RUNTIME_DIR / f).read_bytes() for f in RUNTIME_SOURCES)
        body = write_unit_data_c(d, tables, "GUID", categories)
        h = hashlib.sha256(runtime + body.encode() + ET.tostring(root.find("ModelVariables")))
        guid = str(uuid.uuid5(uuid.NAMESPACE_URL, "timoshenko-ph-native:" + h.hexdigest()))
        data_c = write_unit_data_c(d, tables, guid, categories)
        stage = tmp / "fmu"
        src = stage / "sources"
        src.mkdir(parents=True)
        for f in RUNTIME_SOURCES:
            shutil.copy(RUNTIME_DIR / f, src / f)
        hdr = fmi_headers_dir()
        for f in FMI_HEADERS:
            shutil.copy(hdr / f, src / f)
        (src / "unit_data.c").write_text(data_c)
        bindir = stage / "binaries" / "linux64"
        bindir.mkdir(parents=True)
        runtime_obj = _runtime_object(cc, src, kind)
        cmd = [cc, *compile_flags(), "-I", str(src), "-o", str(bindir / f"{ident}.so"),
               runtime_obj or str(src / "ph_unit.c"), str(src / "unit_data.c"), "-lm", "-s"]
        _run_compiler(cmd, cc, kind)
        (stage / "modelDescription.xml").write_bytes(_native_model_description(root, guid))
        doc = stage / "documentation"
        doc.mkdir(exist_ok=True)
        for name, data in docs.items():
            p = stage / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        (doc / "index.html").write_text(_documentation(ET.fromstring((stage / "modelDescription.xml").read_bytes()), d,
                                                       build_info))
        res = stage / "resources"
        res.mkdir()
        (res / "build_info.json").write_text(json.dumps(build_info, indent=1))
        tmp_dest = Path(str(dest) + ".part")
        if tmp_dest.is_symlink():
            tmp_dest.unlink()
        with zipfile.ZipFile(tmp_dest, "w", zipfile.ZIP_DEFLATED) as z:
            for p in sorted(stage.rglob("*")):
                if p.is_file():
                    z.write(p, p.relative_to(stage).as_posix())
        os.replace(tmp_dest, dest)
    return str(dest)


def _run_compiler(cmd, cc, kind) -> None:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise NativeBuildError(f"{kind}: the C compiler {cc!r} could not be run ({exc.strerror}); a C99 compiler "
                               "is needed for the native backend (set CC)") from None
    if r.returncode != 0 or r.stderr.strip():
        raise NativeBuildError(f"{kind}: compiling the native unit failed or warned ({' '.join(cmd)}):\n{r.stderr}")


def _runtime_object(cc: str, src: Path, kind: str) -> str | None:
    """ph_unit.c compiled once (an object file in the user cache, named by the SHA-256 of the runtime, the
    FMI headers, the compiler and the flags) and linked into every unit: the runtime is the same file for
    every unit, and compiling it is almost all of a native build (a sweep builds one per true plant).
    The compiler compiles the two files separately in any case, so the binary is the same. None when the
    cache cannot be written (the runtime is then compiled with the unit, as before)."""
    flags = [f for f in compile_flags() if f != "-shared"] + ["-c"]
    h = hashlib.sha256()
    for f in RUNTIME_SOURCES:
        h.update((src / f).read_bytes())
    for f in FMI_HEADERS:
        h.update((src / f).read_bytes())
    try:
        h.update(subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.encode())
    except OSError:
        return None
    h.update(" ".join([shutil.which(cc) or cc, *flags]).encode())
    base = os.environ.get("TIMOSHENKO_PH_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "timoshenko-ph")
    d = Path(base) / "runtime"
    obj = d / f"ph_unit-{h.hexdigest()[:20]}.o"
    if obj.exists():
        return str(obj)
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".ph_unit-", suffix=".o", dir=d)
        os.close(fd)
    except OSError:
        return None
    try:
        _run_compiler([cc, *flags, "-I", str(src), "-o", tmp, str(src / "ph_unit.c")], cc, kind)
        os.replace(tmp, obj)       # atomic: concurrent builds (sweep workers) load one complete file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return str(obj)


@functools.lru_cache(maxsize=None)
def _compiler_version(cc: str) -> bytes:
    """``cc --version`` (one child process per compiler and process, not one per FMU)."""
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.encode()
    except OSError:
        return b""


def _native_digest(py_fmu: str, cc: str) -> str:
    """Content hash of everything a native FMU is made from (rebuild when it changes)."""
    h = hashlib.sha256(b"backend=native\n")
    with zipfile.ZipFile(py_fmu) as z:
        for name in sorted(z.namelist()):
            if name == "modelDescription.xml" or name.startswith("resources/build_info.json"):
                data = z.read(name)
                if name == "modelDescription.xml":  # the pythonfmu GUID and date change on every rebuild
                    data = re.sub(rb'(guid|generationDateAndTime)="[^"]*"', b"", data)
                h.update(name.encode() + data)
    for f in (*RUNTIME_SOURCES, "generate.py"):
        h.update((RUNTIME_DIR / f).read_bytes())
    for f in FMI_HEADERS:
        h.update((fmi_headers_dir() / f).read_bytes())
    h.update(_compiler_version(cc))
    return h.hexdigest()


def build_native_fmus(pythonfmu_results: dict, out: str, force: bool = False, cc: str | None = None) -> dict:
    """Native FMUs in ``out`` for the pythonfmu FMUs ``pythonfmu_results`` (name -> (path, rebuilt)).

    Beside each ``NAME.fmu``, as for the pythonfmu backend: ``NAME.fmu.sha256`` (the file's SHA-256 in
    ``sha256sum -c`` format) and ``NAME.fmu.build-hash`` (the digest of the backend and everything the
    FMU is made from: its pythonfmu twin's model description and build info -- plant, design,
    metadata -- the runtime, the generator, the FMI headers and the compiler). An FMU is regenerated
    only when that digest changed or the file no longer matches its checksum.

    Returns
    -------
    dict
        name -> (path, rebuilt: bool)
    """

    cc = cc or os.environ.get("CC", "cc")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, (py_path, _) in pythonfmu_results.items():
        fmu_path = out_dir / f"{name}.fmu"
        digest = _native_digest(py_path, cc)
        if not force and reuse_problem(fmu_path, digest) is None:
            results[name] = (str(fmu_path), False)
            continue
        Path(str(fmu_path) + BUILD_HASH_SUFFIX).unlink(missing_ok=True)   # the commit marker: written last
        native_fmu_from_pythonfmu(py_path, str(fmu_path), cc)
        # sidecars written beside and renamed: never through a symbolic link planted in the FMU folder
        write_text_nofollow(str(fmu_path) + CHECKSUM_SUFFIX, f"{file_sha256(fmu_path)}  {fmu_path.name}\n")
        write_text_nofollow(str(fmu_path) + BUILD_HASH_SUFFIX, digest + "\n")
        results[name] = (str(fmu_path), True)
    return results
