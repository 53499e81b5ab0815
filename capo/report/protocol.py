"""The protocol block: what every cell of a report was trained and tested with, as text.

:func:`cell_protocol` turns one cell config into text values keyed like
:data:`PROTOCOL_COLUMNS` (the scenario, training budget, batch size, learning rate,
start, selection rule, K at training, weight refresh, seeds, test episodes, test seed, K at
test, control-error stride); :func:`protocol_of` collects the distinct values over cells.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from capo.report.columns import Column

PROTOCOL_COLUMNS: tuple[Column, ...] = tuple(Column(key, label) for key, label in (
    ("scenario", "Scenario"),
    ("budget", "Training budget"),
    ("batch_size", "Batch size"),
    ("lr", "Learning rate"),
    ("start", "Start"),
    ("selection", "Selection rule"),
    ("k_train", "K at training"),
    ("weight_refresh", "Planner-derived weights (grad_*, cf_*)"),
    ("seeds", "Training seeds"),
    ("test_episodes", "Test episodes per cell"),
    ("test_seed", "Test episode seed"),
    ("k_test_learned", "K at test, learned models"),
    ("k_test_oracle", "K at test, oracle"),
    ("control_error_every", "Control error scored on"),
))
_SELECTION = {"auto": "the best held-out state, on the control error for objectives whose metric is the control "
                      "error, else on the NLL",
              "objective": "the best held-out state on the objective's metric",
              "nll": "the best held-out state on the NLL",
              "last": "the final state (held-out frames score the learning curve only)"}


def _budget(train: Mapping[str, Any]) -> str:
    """``N steps`` or ``N epochs``; "at most" with early stopping (every rule but ``last``)."""
    steps = int(train.get("steps") or 0)
    if steps > 0:
        text = f"{steps} step{'s' * (steps != 1)}"
    elif train.get("epochs") is not None:
        epochs = int(train["epochs"])
        text = f"{epochs} epoch{'s' * (epochs != 1)}"
    else:
        return "not recorded"
    every = int(train.get("eval_every") or 0)
    if steps > 0 and every > 0:
        text += f" (held-out scoring every {every} steps)"
    patience = train.get("patience")
    if train.get("select_on") == "last" or patience is None:
        return text
    return f"{text} at most (early stopping, patience {patience})"


def _start(train: Mapping[str, Any]) -> str:
    init = str(train.get("init") or "scratch")  # stores before train.init trained from scratch
    if init == "pretrained":
        steps = train.get("pretrain_steps")
        return f"pretrained ({steps} NLL pretraining steps)" if steps is not None else "pretrained"
    return init


def _selection(train: Mapping[str, Any]) -> str:
    rule = train.get("select_on")
    if rule is None:
        return "not recorded"
    text = f"{rule}: {_SELECTION[rule]}" if rule in _SELECTION else str(rule)
    holdout = train.get("holdout")
    return text + (f"; {100 * float(holdout):g}% held out" if holdout is not None else "")


def _weight_refresh(train: Mapping[str, Any]) -> str:
    refresh = int(train.get("weight_refresh", 1))  # absent: stores before the option, every batch
    if refresh == 1:
        return "recomputed every batch"
    if refresh == 0:
        return "computed in the first pass, reused after"
    return f"recomputed every {refresh} passes, reused between"


def cell_protocol(config: Mapping[str, Any]) -> dict[str, str]:
    """One cell config's protocol values as text (:data:`PROTOCOL_COLUMNS` keys).

    A trained cell (``train`` present) gives every key; a baseline only the scenario and
    the test keys. ``train.init`` / ``train.pretrain_steps`` may be absent (older stores):
    ``scratch``.
    """
    out: dict[str, str] = {}
    if config.get("scenario") is not None:
        out["scenario"] = str(config["scenario"])
    train = config.get("train")
    if isinstance(train, Mapping) and config.get("kind", "trained") != "baseline":
        if "k" not in train:
            k_train = "not recorded"
        else:  # None: each objective keeps its own sample count
            k_train = "the objective's default" if train["k"] is None else str(train["k"])
        out.update(budget=_budget(train), batch_size=str(train.get("batch_size", "not recorded")),
                   lr=f"{train['lr']:g}" if "lr" in train else "not recorded", start=_start(train),
                   selection=_selection(train), k_train=k_train, weight_refresh=_weight_refresh(train),
                   seeds=str(config.get("seed", "not recorded")))
    ev = config.get("eval")
    if isinstance(ev, Mapping):
        for key, name in (("test_episodes", "episodes"), ("test_seed", "seed"), ("k_test_learned", "k_learned"),
                          ("k_test_oracle", "k_oracle")):
            if name in ev:
                out[key] = str(ev[name])
        every = int(ev.get("control_error_every", 1))  # absent: stores before the option, every step
        out["control_error_every"] = "every step" if every == 1 else f"one step in {every} (t % {every} == 0)"
    return out


def _numeric(v: str) -> tuple[bool, int, str]:
    return (False, int(v), v) if v.lstrip("-").isdigit() else (True, 0, v)


def protocol_of(configs: Iterable[Mapping[str, Any]]) -> dict[str, tuple[str, ...]]:
    """The distinct protocol values over cell configs (in order of appearance; seeds sorted)."""
    values: dict[str, list[str]] = {c.key: [] for c in PROTOCOL_COLUMNS}
    for config in configs:
        for k, v in cell_protocol(config).items():
            if v not in values[k]:
                values[k].append(v)
    values["seeds"].sort(key=_numeric)
    return {k: tuple(v) for k, v in values.items() if v}
