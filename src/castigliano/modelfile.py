"""Model files (TOML): the single source of truth of a robot's parameters.

Format (documented in full in ``docs/model-file.md``)::

    [model]
    name = "mybiped"
    base = "spatial"            # "planar" (x, z, pitch) or "spatial" (free flyer)
    length_scale = 1.0          # [m] optional; moments / length_scale are compared with forces
    gravity = 9.81              # [m/s^2] optional
    passive = []                # optional: unactuated joints without spring (zero torque)

    [multibody]
    urdf = "mybiped.urdf"       # relative to this file; or builder = "exo2d" + an [exo2d] table

    [[contact]]
    name = "left"
    frame = "l_sole"            # a frame of the URDF (link or fixed joint)
    point = [0.0, 0.0, -0.02]   # optional offset in that frame [m]: where the wrench is expressed
    sole = [[-0.1, -0.05], [0.1, -0.05], [0.1, 0.05], [-0.1, 0.05]]   # optional [m]
    kind = "flat"               # optional: "flat" (full wrench), "point" (force only), "line" (no moment about axis)
    axis = [0.0, 1.0, 0.0]      # line contacts: the line's direction in the contact frame (default y)
    friction = 1.0              # optional: friction coefficient of |F_t| <= mu F_z

    [[compliance]]
    joint = "l_knee"
    law = "cubic"               # "linear" | "cubic" | "tabulated"
    k = [0.0, 400.0, 0.0, 1.0e4]
    deflection_range = [-0.3, 0.3]

    [log]                       # optional: ROS 2 bag topics -> log columns (docs/log-format.md)
    joint_states = "/joint_states"

    [imu]                       # optional: where the IMU of the imu.* log columns sits
    frame = "pelvis"            # a frame of the multibody (default: the base body)
    position = [0.0, 0.0, 0.1]  # [m] in that frame (default 0)
    rpy = [0.0, 0.0, 0.0]       # [rad] roll, pitch, yaw of the IMU axes in that frame (default 0)
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import tomllib

from castigliano import _params as P
from castigliano import exo2d
from castigliano.errors import ModelError
from castigliano.imu import mount_from_spec
from castigliano.laws import ComplianceLaw, CubicLaw, LinearLaw, TabulatedLaw
from castigliano.model import (
    FRICTION,
    FRICTION_VELOCITY,
    LAW_SIGMA,
    LINK_RESOLUTION,
    MOTOR_RESOLUTION,
    CompliantElement,
    RobotModel,
    add_contact_frame,
    root_joint,
)

BUILTIN_MODELS = ("exo2d",)


def builtin_model_path(name: str) -> Path:
    """Path of a built-in model file shipped in the package."""
    if name not in BUILTIN_MODELS:
        raise ModelError(
            f"no built-in model {name!r}; built-in models: {', '.join(BUILTIN_MODELS)}", parameter="model", value=name
        )
    return Path(str(resources.files("castigliano") / "models" / f"{name}.toml"))


def load_model(name_or_path: str | Path) -> RobotModel:
    """Load a built-in model by name (``"exo2d"``) or a model file by path."""
    p = Path(name_or_path)
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_MODELS and not p.exists():
        p = builtin_model_path(name_or_path)
    if not p.exists():
        raise ModelError(
            f"model file {str(p)!r} not found (built-in models: {', '.join(BUILTIN_MODELS)})",
            parameter="model",
            value=str(name_or_path),
        )
    try:
        if p.is_dir():
            raise ModelError(f"{p} is a directory, not a model file (.toml)", parameter="model", value=str(p))
        text = p.read_bytes().decode("utf-8-sig")  # a UTF-8 byte-order mark (some Windows editors) is fine
        spec = tomllib.loads(text)
    except UnicodeDecodeError as exc:
        raise ModelError(
            f"{p}: not a text file (model files are UTF-8 TOML): {exc.reason} at byte {exc.start}",
            parameter="model",
            value=str(p),
        ) from exc
    except OSError as exc:
        raise ModelError(f"{p}: cannot read the file: {exc}", parameter="model", value=str(p)) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{p}: not valid TOML: {exc}", parameter="model", value=str(p)) from exc
    return model_from_spec(spec, base_dir=p.parent, source=p)


def model_from_spec(spec: Mapping[str, Any], *, base_dir: Path | None = None, source: Path | None = None) -> RobotModel:
    """Build a :class:`RobotModel` from a parsed model file."""
    P.check_keys(spec, {"model", "multibody", "contact", "compliance", "exo2d", "imu", "log"}, "")
    m = P.table(spec, "model", "")
    P.check_keys(m, {"name", "description", "base", "length_scale", "gravity", "passive"}, "model")
    name = P.string(m, "name", "model")
    base = P.string(m, "base", "model")
    if base not in ("planar", "spatial"):
        raise ModelError(f"must be 'planar' or 'spatial', got {base!r}", parameter="model.base", value=base)
    length_scale = P.number(m, "length_scale", "model", default=1.0, positive=True)
    gravity = P.number(m, "gravity", "model", default=9.81, positive=True)
    passive = m.get("passive", [])
    if not isinstance(passive, list) or not all(isinstance(x, str) for x in passive):
        raise ModelError("must be a list of joint names", parameter="model.passive", value=passive)

    pin_model = _multibody(spec, base, base_dir)
    pin_model.gravity = pin.Motion(np.array([0.0, 0.0, -gravity]), np.zeros(3))
    if "imu" in spec:  # checked now (a typo or an unknown frame is a ModelError at load time)
        mount_from_spec(spec["imu"], pin_model, base)

    contacts = []
    raw_contacts = spec.get("contact", [])
    if not isinstance(raw_contacts, list) or not raw_contacts:
        raise ModelError("at least one [[contact]] table is needed", parameter="contact")
    for i, c in enumerate(raw_contacts):
        path = f"contact[{i}]"
        P.check_keys(c, {"name", "frame", "point", "sole", "kind", "axis", "friction"}, path)
        cname = P.string(c, "name", path)
        path = f"contact.{cname}"
        frame = P.string(c, "frame", path)
        if not pin_model.existFrame(frame):
            from castigliano.errors import UnknownNameError

            raise UnknownNameError(frame, "frame", [f.name for f in pin_model.frames], parameter=f"{path}.frame")
        if "point" in c:
            point = P.vector(c, "point", path, 3)
            frame = add_contact_frame(pin_model, f"{cname}_contact_point", frame, point)
        sole = None
        if "sole" in c:
            try:
                sole = np.asarray(c["sole"], dtype=float)
            except (TypeError, ValueError):
                raise ModelError("must be a list of [x, y] points", parameter=f"{path}.sole", value=c["sole"]) from None
            if sole.ndim != 2 or sole.shape[1] != 2 or sole.shape[0] < 3 or not np.all(np.isfinite(sole)):
                raise ModelError("must be at least 3 finite [x, y] points", parameter=f"{path}.sole", value=c["sole"])
        kind = P.string(c, "kind", path) if "kind" in c else "flat"
        axis = P.vector(c, "axis", path, 3) if "axis" in c else None
        friction = P.number(c, "friction", path, default=FRICTION, positive=True)
        contacts.append((cname, frame, sole, kind, axis, friction))

    elements = []
    raw = spec.get("compliance", [])
    if not isinstance(raw, list):
        raise ModelError("must be an array of tables [[compliance]]", parameter="compliance")
    for i, c in enumerate(raw):
        joint = P.string(c, "joint", f"compliance[{i}]")
        path = f"compliance.{joint}"
        elements.append(
            CompliantElement(
                joint=joint,
                law=law_from_spec(c, path),
                kind="rotational",  # fixed by RobotModel from the joint type
                encoder=P.boolean(c, "encoder", path, default=True),
                source=str(c.get("source", "")),
                link_resolution=P.number(c, "link_resolution", path, positive=True, default=LINK_RESOLUTION),
                motor_resolution=P.number(c, "motor_resolution", path, positive=True, default=MOTOR_RESOLUTION),
                law_sigma=P.number(c, "sigma", path, default=LAW_SIGMA, nonnegative=True),
                damping=P.number(c, "damping", path, default=0.0, nonnegative=True),
                friction=P.number(c, "friction", path, default=0.0, nonnegative=True),
                friction_velocity=P.number(c, "friction_velocity", path, default=FRICTION_VELOCITY, positive=True),
                viscous=P.number(c, "viscous", path, default=0.0, nonnegative=True),
            )
        )
    model = RobotModel(
        name,
        pin_model,
        base,  # type: ignore[arg-type]
        contacts,
        elements,
        passive=passive,
        length_scale=length_scale,
        spec=spec,
        source=source,
    )
    if "log" in spec:  # the ROS 2 bag mapping (castigliano.rosbag, docs/log-format.md): checked at load time
        from castigliano.errors import InputError
        from castigliano.rosbag import check_mapping, model_mapping

        try:
            check_mapping(model_mapping(model), model)
        except InputError as exc:
            raise ModelError(str(exc).split("] ", 1)[-1], parameter=exc.parameter) from None
    return model


def law_from_spec(c: Mapping[str, Any], path: str) -> ComplianceLaw:
    """A compliance law from one ``[[compliance]]`` table."""
    kind = P.string(c, "law", path)
    common = {
        "joint",
        "law",
        "encoder",
        "source",
        "link_resolution",
        "motor_resolution",
        "sigma",
        "damping",
        "friction",
        "friction_velocity",
        "viscous",
    }
    if kind == "linear":
        P.check_keys(c, common | {"stiffness", "preload"}, path)
        return LinearLaw(
            P.number(c, "stiffness", path, positive=True),
            P.number(c, "preload", path, default=0.0),
            parameter=path,
        )
    if kind == "cubic":
        P.check_keys(c, common | {"k", "deflection_range"}, path)
        k = P.vector(c, "k", path, 4)
        rng = P.vector(c, "deflection_range", path, 2)
        if not k[1] > 0:
            raise ModelError(f"k1 (linear stiffness) must be > 0, got {k[1]}", parameter=f"{path}.k", value=list(k))
        return CubicLaw(*k, deflection_range=(rng[0], rng[1]), parameter=path)
    if kind == "tabulated":
        P.check_keys(c, common | {"deflection", "load"}, path)
        return TabulatedLaw(P.vector(c, "deflection", path, None), P.vector(c, "load", path, None), parameter=path)
    raise ModelError(f"unknown law {kind!r}; use 'linear', 'cubic' or 'tabulated'", parameter=f"{path}.law", value=kind)


def _multibody(spec: Mapping[str, Any], base: str, base_dir: Path | None) -> pin.Model:
    mb = P.table(spec, "multibody", "")
    P.check_keys(mb, {"urdf", "builder"}, "multibody")
    if ("urdf" in mb) == ("builder" in mb):
        raise ModelError("give exactly one of 'urdf' or 'builder'", parameter="multibody")
    if "builder" in mb:
        builder = P.string(mb, "builder", "multibody")
        if builder != "exo2d":
            raise ModelError(
                f"unknown builder {builder!r}; available: exo2d", parameter="multibody.builder", value=builder
            )
        if base != "planar":
            raise ModelError(
                "the exo2d builder makes a planar model: set base = 'planar'", parameter="model.base", value=base
            )
        xml = exo2d.urdf(P.table(spec, "exo2d", ""), name=str(spec["model"].get("name", "exo2d")))
    else:
        rel = Path(P.string(mb, "urdf", "multibody"))
        path = rel if rel.is_absolute() or base_dir is None else base_dir / rel
        if not path.exists():
            raise ModelError(f"URDF file {str(path)!r} not found", parameter="multibody.urdf", value=str(rel))
        xml = path.read_text()
    _check_inertials(xml, "multibody.urdf" if "urdf" in mb else "multibody")
    try:
        return pin.buildModelFromXML(xml, root_joint(base), "root_joint")  # type: ignore[arg-type]
    except (RuntimeError, ValueError) as exc:
        raise ModelError(f"Pinocchio could not build the multibody: {exc}", parameter="multibody") from exc


def _check_inertials(xml: str, parameter: str) -> None:
    """Refuse ``<mimic>`` joints (Pinocchio's URDF reader would make them independent) and
    non-physical ``<inertial>`` blocks, naming the joint or link: a mass <= 0, or an inertia
    tensor with a negative principal moment or breaking their triangle inequality (``I1 + I2 >=
    I3``; a point mass, all zero, is fine): Pinocchio would take them and every estimate would be
    wrong."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise ModelError(f"the URDF is not valid XML: {exc}", parameter=parameter) from exc
    for joint in root.iter("joint"):
        mimic = joint.find("mimic")
        if mimic is not None:
            name = joint.get("name", "?")
            raise ModelError(
                f"joint {name!r} mimics {mimic.get('joint', '?')!r}: mimic joints are not supported (they would load "
                "as independent joints); model the coupling without <mimic> or lock the joint",
                parameter=parameter,
                value=name,
            )
    for link in root.iter("link"):
        name = link.get("name", "?")
        inertial = link.find("inertial")
        if inertial is None:
            continue
        mass_el = inertial.find("mass")
        try:
            mass = float(mass_el.get("value", "nan")) if mass_el is not None else float("nan")
        except ValueError:
            mass = float("nan")
        if not (np.isfinite(mass) and mass > 0):
            raise ModelError(f"link {name!r}: the mass must be > 0 [kg], got {mass}", parameter=parameter, value=name)
        it = inertial.find("inertia")
        if it is None:
            continue
        try:
            v = {k: float(it.get(k, "0")) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        except ValueError:
            raise ModelError(f"link {name!r}: non-numeric inertia", parameter=parameter, value=name) from None
        tensor = np.array(
            [[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]], [v["ixz"], v["iyz"], v["izz"]]]
        )
        if not np.all(np.isfinite(tensor)):
            raise ModelError(f"link {name!r}: non-finite inertia", parameter=parameter, value=name)
        moments = np.sort(np.linalg.eigvalsh(tensor))
        scale = max(float(moments[-1]), 1e-300)
        # a point mass (all moments 0) is physical; negative moments or I1 + I2 < I3 are not
        if moments[0] < -1e-12 * scale or moments[0] + moments[1] < moments[2] * (1 - 1e-9) - 1e-12 * scale:
            raise ModelError(
                f"link {name!r}: the inertia tensor is not physical (principal moments {moments.tolist()} "
                "must be > 0 with I1 + I2 >= I3)",
                parameter=parameter,
                value=name,
            )
