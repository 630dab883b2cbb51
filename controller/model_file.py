"""The model file: a versioned JSON document holding the networks f_hat and g_hat.

    {
      "format": "hil-fwn-model",  "version": 1,
      "inputs": ["x1_rad", "x2_rad_s"],
      "description": "...", "provenance": {...free-form: who made it, from what...},
      "networks": {
        "f": {"input_scale": [1.0, 10.0],        # the network sees x_j / input_scale_j
              "rules": [{"dilation": M, "center": [..n], "width": [..n], "shape": [..n],
                          "theta0": 1.0,
                          "wavelets": [{"translation": [..n], "weight": w}, ...]}, ...]},
        "g": {...same...}
      }
    }

One rule is one sub-wavelet-network with a single dilation (the paper's Tables 1-2);
"shape" is p3 in (0, 5]; theta0 is the initial adaptive parameter of the rule.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from controller.errors import ModelFileError
from controller.fwn import DILATION_MAX, FWN, Rule

FORMAT = "hil-fwn-model"
VERSION = 1
DEFAULT_MODEL = "default.json"


@dataclass(frozen=True)
class Model:
    f: FWN
    g: FWN
    description: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)
    inputs: tuple[str, ...] = ("x1_rad", "x2_rad_s")


def _rule_from(d: Any, where: str) -> Rule:
    if not isinstance(d, dict):
        raise ModelFileError(f"{where} must be an object, got {type(d).__name__}")
    dilation = d.get("dilation")
    if isinstance(dilation, bool) or not isinstance(dilation, int) or abs(dilation) > DILATION_MAX:
        raise ModelFileError(f"{where}.dilation must be an integer in [-{DILATION_MAX}, {DILATION_MAX}], "
                             f"got {dilation!r}")
    if not isinstance(d.get("wavelets"), list):
        raise ModelFileError(f"{where}.wavelets must be a list, got {d.get('wavelets')!r:.60}")
    try:
        wavelets = d["wavelets"]
        return Rule(
            dilation=dilation, center=tuple(map(float, d["center"])),
            width=tuple(map(float, d["width"])), shape=tuple(map(float, d["shape"])),
            translations=tuple(tuple(map(float, w["translation"])) for w in wavelets),
            weights=tuple(float(w["weight"]) for w in wavelets), theta0=float(d.get("theta0", 1.0)),
        )
    except KeyError as e:
        raise ModelFileError(f"{where}: missing field {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{where}: bad value ({e})") from None


def _net_from(d: Any, name: str) -> FWN:
    if not isinstance(d, dict) or not isinstance(d.get("rules"), list):
        raise ModelFileError(f"networks.{name} must be an object with a list 'rules'")
    rules = tuple(_rule_from(r, f"networks.{name}.rules[{i}]") for i, r in enumerate(d["rules"]))
    scale = d.get("input_scale")
    try:
        return FWN(rules, None if scale is None else tuple(map(float, scale)))
    except ModelFileError as e:
        raise ModelFileError(f"networks.{name}: {e}") from None


def model_from_dict(doc: Any) -> Model:
    if not isinstance(doc, dict):
        raise ModelFileError("a model file must hold a JSON object")
    if doc.get("format") != FORMAT:
        raise ModelFileError(f"format must be {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != VERSION:
        raise ModelFileError(f"version {doc.get('version')!r} is not supported (this build reads {VERSION})")
    nets = doc.get("networks")
    if not isinstance(nets, dict) or set(nets) != {"f", "g"}:
        raise ModelFileError("networks must hold exactly 'f' and 'g'")
    f, g = _net_from(nets["f"], "f"), _net_from(nets["g"], "g")
    inputs = doc.get("inputs", ["x1_rad", "x2_rad_s"])
    if not isinstance(inputs, list) or not all(isinstance(v, str) for v in inputs):
        raise ModelFileError(f"inputs must be a list of input names, got {inputs!r:.60}")
    inputs = tuple(inputs)
    for key, kind in (("description", str), ("provenance", dict)):
        if key in doc and not isinstance(doc[key], kind):
            raise ModelFileError(f"{key} must be {'a string' if kind is str else 'an object'}, "
                                 f"got {doc[key]!r:.60}")
    if f.n_inputs != len(inputs) or g.n_inputs != len(inputs):
        raise ModelFileError(f"networks must take {len(inputs)} inputs {inputs}, got f:{f.n_inputs} g:{g.n_inputs}")
    return Model(f, g, str(doc.get("description", "")), dict(doc.get("provenance", {})), inputs)


def _net_to(net: FWN) -> dict[str, Any]:
    return {"input_scale": list(net.scale), "rules": [
        {"dilation": r.dilation, "center": list(r.center), "width": list(r.width), "shape": list(r.shape),
         "theta0": r.theta0,
         "wavelets": [{"translation": list(t), "weight": w} for t, w in zip(r.translations, r.weights)]}
        for r in net.rules]}


def model_to_dict(model: Model) -> dict[str, Any]:
    return {"format": FORMAT, "version": VERSION, "inputs": list(model.inputs),
            "description": model.description, "provenance": model.provenance,
            "networks": {"f": _net_to(model.f), "g": _net_to(model.g)}}


def model_text(model: Model) -> str:
    return json.dumps(model_to_dict(model), indent=1) + "\n"


def shipped_models() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("controller").joinpath("models").iterdir()
                  if p.name.endswith(".json"))


def load_model(path: str | Path | None = None) -> Model:
    """Read a model file; None means the shipped default model, a bare name a shipped model."""
    if path is None:
        path = DEFAULT_MODEL[:-5]
    shipped = resources.files("controller").joinpath("models", f"{path}.json")
    try:
        if not Path(path).exists() and shipped.is_file():
            text = shipped.read_text()
            where = f"shipped model {path}"
        else:
            text = Path(path).read_text()
            where = str(path)
    except OSError as e:
        raise ModelFileError(f"cannot read model file {path}: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ModelFileError(f"{path}: not a model file (not UTF-8 text: byte {e.object[e.start]:#04x} "
                             f"at offset {e.start})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{where}: not valid JSON ({e})") from None
    try:
        return model_from_dict(doc)
    except ModelFileError as e:
        raise ModelFileError(f"{where}: {e}") from None


def save_model(model: Model, path: str | Path) -> None:
    Path(path).write_text(model_text(model))
