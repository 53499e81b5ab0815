"""What the tables and the grid know of a plugin, read from the plugin class itself.

An objective class declares its ``label``, ``latex`` label, ``group`` ("baseline" /
"ours" / "other"), ``order`` (its row position), the model family it trains
(``predictor``) and whether it is that family's plain likelihood
(``likelihood_of_family``, the grid's pretraining objective). A predictor class declares
the same display facts for its reference row (group "reference", never ranked) and its
test-time ``default_k``. A third-party plugin that sets none of them is shown under its
registered name, in group "other", after the built-ins; label, LaTeX label and position are
never inherited from a base class. Nothing here is a list of names:
adding a plugin needs no edit to ``capo/``.

Example::

    >>> display_info("cf_max").latex
    'R2P2 Weight$_{\\pi k}$'
    >>> sorted(["cf_max", "nll", "oracle"], key=order_key)
    ['nll', 'oracle', 'cf_max']
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from capo.registry import OBJECTIVES, PREDICTORS, UnknownNameError

GROUPS = ("baseline", "reference", "ours", "other")


@dataclass(frozen=True)
class DisplayInfo:
    """How an objective (or a reference predictor) is shown: label, LaTeX label, group, position."""

    name: str
    label: str
    latex: str
    group: str  # one of GROUPS; "reference" rows (oracle, constant velocity) are not ranked
    order: float = math.inf

    @property
    def ranked(self) -> bool:
        return self.group != "reference"


_LATEX_SPECIALS = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                   "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
                   "Δ": r"$\Delta$", "–": "--", "×": r"$\times$", "±": r"$\pm$", "−": "-", "†": r"$\dagger$"}


def latex_escape(text: str) -> str:
    """Text safe for LaTeX (special characters escaped; a plugin name such as ``my_obj``)."""
    return "".join(_LATEX_SPECIALS.get(ch, ch) for ch in text)


def _plugin_class(name: str) -> Any | None:
    """The objective class registered as ``name``, else the predictor class, else None."""
    for registry in (OBJECTIVES, PREDICTORS):
        if name in registry.names():
            try:
                return registry.get(name)
            except Exception:  # noqa: BLE001 -- a plugin that fails to import is shown by name, not a crash of the report
                return None
    return None


def display_info(name: str) -> DisplayInfo:
    """Display facts of the objective or predictor registered as ``name`` (raw name if unknown)."""
    cls = _plugin_class(name)
    # Label, LaTeX label and position are read from the class itself, not inherited: a plugin that
    # subclasses NLLObjective and sets only its label must not show NLL's LaTeX label or take its row.
    own = vars(cls) if cls is not None else {}
    label = own.get("label") or name
    latex = own.get("latex") or latex_escape(label)
    group = getattr(cls, "group", "other")
    if group not in GROUPS:
        group = "other"
    order = float(own.get("order", math.inf))
    return DisplayInfo(name, label, latex, group, order)


def order_key(name: str) -> tuple[float, str]:
    """Sort key of a row: declared position, then name."""
    return display_info(name).order, name


def default_objectives() -> tuple[str, ...]:
    """Every registered objective, in table order: a grid's default ``objectives``."""
    return tuple(sorted(OBJECTIVES.names(), key=order_key))


def model_family(objective: str) -> str:
    """The predictor family (a registered predictor name) that ``objective`` trains."""
    return OBJECTIVES.get(objective).predictor


def pretrain_objective(family: str) -> str:
    """The plain-likelihood objective of a model family (the grid pretrains with it)."""
    for name in default_objectives():
        cls = OBJECTIVES.get(name)
        if getattr(cls, "likelihood_of_family", False) and cls.predictor == family:
            return name
    raise UnknownNameError(f"no registered objective is the plain likelihood of model family {family!r} "
                           f"(set likelihood_of_family = True on one); known objectives: "
                           f"{', '.join(OBJECTIVES.names())}")


def default_k(predictor: str) -> int:
    """Test-time samples per agent of a registered predictor (1 for a checkpoint or unknown name)."""
    cls = PREDICTORS.get(predictor) if predictor in PREDICTORS.names() else None
    return int(getattr(cls, "default_k", 1))
