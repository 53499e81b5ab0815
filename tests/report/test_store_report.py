"""Result store (SQLite, atomic cells, kill safety), report tables, clustered paired statistics, protocol, plots."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import random
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.stats import binomtest

from capo.report import (
    build_report,
    cell_protocol,
    ranks,
    to_csv,
    to_json,
    to_latex,
    to_markdown,
    to_terminal,
    write_tables,
)
from capo.stats import cluster_bootstrap_ci, sign_flip_exact
from capo.store import ResultStore, cell_hash

REPO = Path(__file__).resolve().parents[2]


def _cfg(planner: str = "idm", objective: str = "nll", seed: int = 0, **extra: Any) -> dict[str, Any]:
    return {"scenario": "jaywalk", "planner": planner, "objective": objective, "seed": seed,
            "train": {"epochs": 2, "lr": 1e-3}, **extra}


def _episode(ep: int, outcome: str = "success", **kw: Any) -> dict[str, Any]:
    row = {"episode_seed": ep, "outcome": outcome, "steps": 100 + ep, "distance": 200.0, "speed": 10.0 + ep / 10,
           "jerk": 8.0, "ade": 2.0, "fde": 3.0, "control_error": 0.6, "planner_fallbacks": 0,
           "prediction_fallbacks": 0}
    row.update(kw)
    return row


# -- store ---------------------------------------------------------------------------------


def test_cell_hash_is_canonical() -> None:
    a = _cfg(extra={"b": 1, "a": [1, 2]})
    b = dict(reversed(list(a.items())))
    assert cell_hash(a) == cell_hash(b)
    assert len(cell_hash(a)) == 16 and int(cell_hash(a), 16) >= 0
    assert cell_hash(a) != cell_hash(_cfg(seed=1))


def test_round_trip_with_nan(tmp_path: Path) -> None:
    ckpt = tmp_path / "model.safetensors"
    ckpt.write_bytes(b"weights")
    rows = [_episode(0), _episode(1, "collision", ade=float("nan"), fde=float("nan")), _episode(2, "timeout")]
    cfg = _cfg()
    with ResultStore(tmp_path / "r.sqlite") as store:
        store.mark_running(cfg)
        h = store.finish(cfg, rows, train_log=[{"epoch": 0, "loss": 2.0}, {"epoch": 1, "loss": 1.5}],
                         artifacts={"checkpoint": ckpt}, wall_s=1.25)
        got = store.episodes(planner="idm")
        assert [r["episode_seed"] for r in got] == [0, 1, 2]
        for want, have in zip(rows, got):
            assert have["cell_hash"] == h and have["planner"] == "idm" and have["objective"] == "nll"
            assert have["seed"] == 0 and have["scenario"] == "jaywalk"
            for k, v in want.items():
                if isinstance(v, float) and math.isnan(v):
                    assert isinstance(have[k], float) and math.isnan(have[k])
                else:
                    assert have[k] == v, k
        assert store.train_log(h) == [{"epoch": 0, "loss": 2.0}, {"epoch": 1, "loss": 1.5}]
        art = store.artifacts(h)["checkpoint"]
        assert art["sha256"] == __import__("hashlib").sha256(b"weights").hexdigest()
        (run,) = store.runs()
        assert run["status"] == "done" and run["attempts"] == 1 and run["wall_s"] == 1.25
        assert run["config"] == cfg and {"python", "torch", "numpy", "capo"} <= set(run["versions"])
        assert store.episodes(objective=["cf_max"]) == [] and len(store.episodes(objective=["nll", "x"])) == 3
    # NaN is stored as NULL, not as a float NaN.
    con = sqlite3.connect(tmp_path / "r.sqlite")
    assert con.execute("SELECT count(*) FROM episodes WHERE ade IS NULL").fetchone()[0] == 1


def test_finish_is_atomic(tmp_path: Path) -> None:
    cfg = _cfg()
    with ResultStore(tmp_path / "r.sqlite") as store:
        h = store.finish(cfg, [_episode(i) for i in range(5)], train_log=[{"loss": 1.0}], wall_s=1.0)
        bad = [_episode(0), _episode(1, outcome="exploded")]  # fails after the delete and one insert
        with pytest.raises(sqlite3.IntegrityError):
            store.finish(cfg, bad, train_log=[{"loss": 9.0}], wall_s=2.0)
        assert store.status(h) == "done"
        assert [r["episode_seed"] for r in store.episodes()] == list(range(5))
        assert store.train_log(h) == [{"loss": 1.0}] and store.runs()[0]["wall_s"] == 1.0
        # A fresh cell whose finish fails stays without rows.
        other = _cfg(objective="cf_max")
        h2 = store.mark_running(other)
        with pytest.raises(ValueError):
            store.finish(other, [_episode(0), _episode(1, steps=float("nan"))])
        assert store.status(h2) == "running" and store.episodes(cell_hash=h2) == []


def test_rerun_does_not_duplicate(tmp_path: Path) -> None:
    cfg = _cfg()
    with ResultStore(tmp_path / "r.sqlite") as store:
        for n in (5, 3):
            store.mark_running(cfg)
            h = store.finish(cfg, [_episode(i) for i in range(n)], train_log=[{"epoch": 0}])
        assert len(store.episodes()) == 3 and len(store.train_log(h)) == 1
        assert store.runs()[0]["attempts"] == 2


def test_status_done_hashes_and_failures(tmp_path: Path) -> None:
    a, b, c = _cfg(), _cfg(objective="cf_max"), _cfg(objective="cf_mean")
    with ResultStore(tmp_path / "r.sqlite") as store:
        ha = store.finish(a, [_episode(0)])
        hb = store.mark_running(b)
        hc = store.mark_running(c)
        store.mark_failed(c, "Traceback: boom")
        assert store.done_hashes() == {ha}
        assert (store.status(ha), store.status(hb), store.status(hc)) == ("done", "running", "failed")
        assert store.status("0" * 16) is None
        assert store.runs(status="failed")[0]["error"] == "Traceback: boom"
        # Restarting a done cell drops its rows: rows exist only for done cells.
        store.mark_running(a)
        assert store.status(ha) == "running" and store.episodes() == [] and store.done_hashes() == set()


def test_wal_mode_and_default_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with ResultStore() as store:
        assert store.journal_mode == "wal"
    path = tmp_path / "capo-results" / "results.sqlite"
    assert path.exists()
    assert sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


_WRITER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from capo.store import ResultStore
    db, art = sys.argv[1], Path(sys.argv[2])
    art.write_bytes(b"x" * 4096)
    store = ResultStore(db)
    i = 0
    while True:
        n = 150 + (i * 37) % 100
        cfg = {"scenario": "s", "planner": "idm", "objective": f"o{i % 6}", "seed": 0, "n_rows": n}
        store.mark_running(cfg)
        rows = [{"episode_seed": e, "outcome": "success", "steps": 1, "distance": 1.0, "speed": 1.0,
                 "jerk": 0.0, "ade": float("nan"), "fde": 1.0, "control_error": 0.1} for e in range(n)]
        store.finish(cfg, rows, train_log=[{"epoch": k} for k in range(3)], artifacts={"ckpt": art}, wall_s=0.1)
        if i == 0:
            print("ready", flush=True)
        i += 1
""")


def test_kill_at_any_moment_leaves_whole_cells(tmp_path: Path) -> None:
    rng = random.Random(1234)
    db = tmp_path / "kill.sqlite"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    for _ in range(4):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(db), str(tmp_path / "art.bin")],
                                stdout=subprocess.PIPE, env=env)
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
        time.sleep(rng.uniform(0.0, 0.15))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        with ResultStore(db) as store:
            assert store._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            runs = store.runs()
            assert runs
            for run in runs:
                h = run["cell_hash"]
                n = len(store.episodes(cell_hash=h))
                if run["status"] == "done":
                    assert n == run["config"]["n_rows"]
                    assert len(store.train_log(h)) == 3 and set(store.artifacts(h)) == {"ckpt"}
                else:
                    assert n == 0 and store.train_log(h) == [] and store.artifacts(h) == {}
            orphans = store._conn.execute(
                "SELECT count(*) FROM episodes WHERE cell_hash NOT IN (SELECT cell_hash FROM runs)").fetchone()[0]
            assert orphans == 0


# -- report --------------------------------------------------------------------------------


def _row(planner: str, objective: str, seed: int, ep: int, outcome: str, **kw: Any) -> dict[str, Any]:
    return {"planner": planner, "objective": objective, "seed": seed, "scenario": "jaywalk",
            **_episode(ep, outcome, **kw)}


def _paired_rows() -> list[dict[str, Any]]:
    """2 training seeds x 50 test episodes (episode seeds repeat across seeds).

    Seed 0: cf_max collides on episodes 0-9, nll on 5-24. Seed 1: nll times out on
    episodes 40-44. Per episode, the mean over seeds of cf_max - nll is +1/2 for
    collisions on 0-4, -1/2 on 10-24; for success -1/2 on 0-4, +1/2 on 10-24 and 40-44;
    for timeouts -1/2 on 40-44.
    """
    rows = []
    for i in range(100):
        seed, ep = divmod(i, 50)
        rows.append(_row("idm", "cf_max", seed, ep, "collision" if i < 10 else "success"))
        nll = "collision" if 5 <= i < 25 else ("timeout" if 90 <= i < 95 else "success")
        rows.append(_row("idm", "nll", seed, ep, nll))
    random.Random(0).shuffle(rows)
    return rows


def test_paired_statistics_known_answer() -> None:
    report = build_report(_paired_rows())
    (pc,) = report.paired["idm"]
    assert (pc.objective, pc.reference, pc.episodes, pc.seeds, pc.unpaired) == ("cf_max", "nll", 50, 2, 0)
    col, suc, tmo, spd = pc.collision, pc.success, pc.timeout, pc.speed
    # The episodes are the units: with one discordant seed per episode the sign-flip test
    # is the binomial test of the episodes that moved each way.
    assert (col.b, col.c) == (5, 15) and (suc.b, suc.c) == (20, 5) and (tmo.b, tmo.c) == (0, 5)
    assert col.p_value == pytest.approx(binomtest(5, 20, 0.5, alternative="two-sided").pvalue, rel=1e-9)
    assert suc.p_value == pytest.approx(binomtest(20, 25, 0.5, alternative="two-sided").pvalue, rel=1e-9)
    assert tmo.p_value == pytest.approx(binomtest(0, 5, 0.5).pvalue, rel=1e-9)
    assert col.diff == pytest.approx(-0.10) and suc.diff == pytest.approx(0.15) and tmo.diff == pytest.approx(-0.05)
    assert col.ci_low < -0.10 < col.ci_high and suc.ci_low < 0.15 < suc.ci_high
    assert -1 <= col.ci_low and col.ci_high <= 1
    assert spd.test == "paired t" and spd.diff == 0.0 and spd.p_value == 1.0  # identical speeds
    assert all(t.episodes == 50 and t.seeds == 2 for t in pc.tests.values())
    again = build_report(_paired_rows())
    assert again.paired == report.paired  # fixed bootstrap seed: reproducible


def _seed_rows(seeds: tuple[int, ...]) -> list[dict[str, Any]]:
    """The same 40 episodes for every seed: cf_max collides on 0-5, nll on 3-17; speeds differ by episode."""
    return [_row("idm", obj, s, e, "collision" if lo <= e < hi else "success", speed=10.0 + (e % 7) * shift)
            for s in seeds for e in range(40) for obj, lo, hi, shift in (("cf_max", 0, 6, 0.3), ("nll", 3, 18, 0.1))]


def test_duplicated_seeds_do_not_shrink_the_report_statistics() -> None:
    one, three = build_report(_seed_rows((0,))), build_report(_seed_rows((0, 1, 2)))
    (a,), (b,) = one.paired["idm"], three.paired["idm"]
    assert (a.seeds, b.seeds, a.episodes, b.episodes) == (1, 3, 40, 40)
    for name in ("collision", "success", "timeout", "speed"):
        ta, tb = a.tests[name], b.tests[name]
        assert (tb.diff, tb.ci_low, tb.ci_high) == pytest.approx((ta.diff, ta.ci_low, ta.ci_high), abs=1e-12), name
        assert tb.p_value == pytest.approx(ta.p_value, rel=1e-9), name
    # The table's standard errors are clustered by episode: unchanged by duplicated seeds.
    for obj in ("cf_max", "nll"):
        sa, sb = one.row("idm", obj).summary, three.row("idm", obj).summary
        assert sb["success_rate_se"] == pytest.approx(sa["success_rate_se"])
        assert sb["speed_se"] == pytest.approx(sa["speed_se"])
        assert sb["collisions_se"] == pytest.approx(3 * sa["collisions_se"])  # a count of 3x the rows
        assert three.row("idm", obj).test_episodes == 40 and three.row("idm", obj).episodes == 120


def test_missing_episodes_are_dropped_and_counted() -> None:
    rows = [r for r in _seed_rows((0, 1)) if not (r["objective"] == "nll" and r["episode_seed"] in (0, 1, 2))]
    rows = [r for r in rows if not (r["objective"] == "cf_max" and r["seed"] == 1 and r["episode_seed"] == 39)]
    report = build_report(rows)
    (pc,) = report.paired["idm"]
    assert (pc.episodes, pc.unpaired, pc.seeds) == (36, 4, 2)
    assert pc.collision.dropped == 4 and pc.collision.episodes == 36
    assert any("4 test episodes without a partner" in n for n in report.notes)
    assert "| R2P2 Weight_pik | 36 | 2 | 4 |" in to_markdown(report)
    by_obj = {r["objective"]: r for r in csv.DictReader(io.StringIO(to_csv(report)))}
    assert by_obj["cf_max"]["unpaired_episodes"] == "4" and by_obj["cf_max"]["collision_dropped"] == "4"
    assert to_json(report)["paired"]["idm"]["cf_max"]["unpaired"] == 4


def test_baseline_pairs_with_every_seed_of_the_reference() -> None:
    rows = [r for r in _seed_rows((0, 1, 2)) if r["objective"] == "nll"]
    # a third seed of nll collides on 30-34 as well
    rows = [{**r, "outcome": "collision"} if r["seed"] == 2 and 30 <= r["episode_seed"] < 35 else r for r in rows]
    rows += [_row("idm", "constant_velocity", 0, e, "collision" if e < 10 else "success") for e in range(40)]
    (pc,) = build_report(rows).paired["idm"]
    assert pc.baseline and (pc.objective, pc.episodes, pc.seeds) == ("constant_velocity", 40, 3)
    x = np.array([e < 10 for e in range(40)], dtype=float)
    y = np.array([[3 <= e < 18 or (s == 2 and 30 <= e < 35) for e in range(40)] for s in range(3)], dtype=float)
    d = x - y.mean(axis=0)
    assert pc.collision.diff == pytest.approx(d.mean())
    assert pc.collision.p_value == pytest.approx(sign_flip_exact(np.rint(3 * d)))
    assert (pc.collision.ci_low, pc.collision.ci_high) == pytest.approx(cluster_bootstrap_ci(x - y), abs=1e-12)


def test_bootstrap_ci_reproducible_and_covering() -> None:
    x = np.r_[np.ones(30), np.zeros(70)]
    y = np.r_[np.ones(20), np.zeros(80)]
    a = cluster_bootstrap_ci(x - y, 2000, 0.95, seed=7)
    assert a == cluster_bootstrap_ci(x - y, 2000, 0.95, seed=7)
    assert a[0] < 0.10 < a[1]


def test_missing_reference_and_nan_ade() -> None:
    rows = [_row("stopper", "cf_max", 0, e, "success", ade=float("nan")) for e in range(5)]
    report = build_report(rows)
    assert report.paired["stopper"] == ()
    assert any("no nll cell" in n for n in report.notes)
    md = to_markdown(report)
    assert "n/a" in md and "no nll cell" in md


def _ranked_rows() -> list[dict[str, Any]]:
    """idm: success out of 20 per objective; the oracle is best everywhere but must not be ranked."""
    succ = {"nll": 16, "grad_pred": 18, "cf_max": 19, "attention_weight": 19, "oracle": 20,
            "constant_velocity": 10, "third_party": 12}
    ade = {"nll": 2.0, "grad_pred": 1.9, "cf_max": 2.2, "attention_weight": 2.5, "oracle": 1.5,
           "constant_velocity": float("nan"), "third_party": 2.1}
    return [_row("idm", obj, 5, e, "success" if e < k else "collision", ade=ade[obj])
            for obj, k in succ.items() for e in range(20)]


def _md_line(md: str, label: str) -> list[str]:
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_markdown_ranking_and_order() -> None:
    report = build_report(_ranked_rows())
    md = to_markdown(report)
    # columns: label, success, collisions, speed, jerk, ade, control error
    assert _md_line(md, "R2P2 Weight_pik")[1].startswith("**95.0%**")
    assert _md_line(md, "Attention Weight_alpha")[1].startswith("**95.0%**")  # tie shares bold
    assert _md_line(md, "R2P2 Weight_grad-yhat")[1].startswith("<u>90.0%</u>")
    assert _md_line(md, "R2P2 Weight_pik")[2].startswith("**1**")
    oracle = _md_line(md, "Oracle distribution")
    assert "**" not in oracle[1] and "**" not in oracle[5] and "<u>" not in "".join(oracle)
    assert _md_line(md, "R2P2 Weight_grad-yhat")[5].startswith("**1.90**")  # ADE best without the oracle
    assert _md_line(md, "R2P2 Gain_y")[5].startswith("<u>2.00</u>")
    assert _md_line(md, "Constant velocity")[5] == "n/a"
    assert set(ranks(report, "idm")["oracle"].values()) == {0}
    labels = [r.info.label for r in report.rows["idm"]]
    assert labels == ["R2P2 Gain_y", "R2P2 Weight_grad-yhat", "Oracle distribution", "Constant velocity",
                      "R2P2 Weight_pik", "Attention Weight_alpha", "third_party"]


def test_latex_structure() -> None:
    tex = to_latex(build_report(_ranked_rows()))
    unescaped = tex.replace(r"\{", "").replace(r"\}", "")
    assert unescaped.count("{") == unescaped.count("}")
    depth = 0
    for ch in unescaped:
        depth += {"{": 1, "}": -1}.get(ch, 0)
        assert depth >= 0
    assert tex.count(r"\begin{tabular}") == tex.count(r"\end{tabular}") == 5  # protocol, table, 2 matrices, paired
    assert r"\textbf{95.0\%}" in tex and r"\underline{90.0\%}" in tex and r"\scriptsize{$\pm" in tex
    assert r"third\_party" in tex and "third_party" not in tex.replace(r"third\_party", "")
    assert tex.count("$") % 2 == 0


def test_csv_json_terminal_and_files(tmp_path: Path) -> None:
    report = build_report(_ranked_rows() + _paired_rows())
    rows = list(csv.DictReader(io.StringIO(to_csv(report))))
    assert len(rows) == 7  # cf_max and nll also come from the paired rows: pooled, not repeated
    by_obj = {r["objective"]: r for r in rows}
    assert float(by_obj["cf_max"]["episodes"]) == 120
    assert math.isnan(float(by_obj["constant_velocity"]["ade"]))
    assert int(by_obj["cf_max"]["collision_b"]) >= 0 and math.isnan(float(by_obj["nll"]["paired_episodes"]))
    assert by_obj["cf_max"]["collision_unit"] == "pp" and by_obj["cf_max"]["speed_unit"] == "m/s"
    assert by_obj["constant_velocity"]["kind"] == "baseline" and by_obj["cf_max"]["test_episodes"] == "50"
    data = json.loads(json.dumps(to_json(report), allow_nan=False))
    assert data["tables"]["idm"]["constant_velocity"]["ade"] is None
    assert data["matrix"]["collisions"]["cf_max"]["idm"] == report.row("idm", "cf_max").summary["collisions"]
    assert set(data["paired"]["idm"]) == {o for o in report.objectives if o != "nll"}
    cf = data["paired"]["idm"]["cf_max"]
    assert set(cf) >= {"episodes", "seeds", "unpaired", "collision", "success", "timeout", "speed"}
    assert cf["collision"]["unit"] == "pp" and cf["speed"]["test"] == "paired t"
    cf_pc = next(pc for pc in report.paired["idm"] if pc.objective == "cf_max")
    assert cf["collision"]["diff"] == pytest.approx(100 * cf_pc.collision.diff)  # in percentage points
    assert data["protocol"] is None and "clustered by test episode" in data["statistics"]["se"]
    paths = write_tables(report, tmp_path / "tables")
    assert sorted(p.name for p in paths) == ["table.csv", "table.json", "table.md", "table.tex"]
    assert all(p.stat().st_size > 0 for p in paths)
    from rich.console import Console
    console = Console(file=io.StringIO(), width=200)
    console.print(to_terminal(report))
    text = console.file.getvalue()
    assert "R2P2 Weight_pik" in text and "Δ timeouts pp" in text and "Δ speed m/s" in text and "Protocol" in text


def test_report_from_store(tmp_path: Path) -> None:
    with ResultStore(tmp_path / "r.sqlite") as store:
        by_cell: dict[tuple[str, int], list[dict[str, Any]]] = {}
        for r in _paired_rows():
            by_cell.setdefault((r["objective"], r["seed"]), []).append(r)
        for (obj, seed), rows in by_cell.items():
            store.finish(_cfg(objective=obj, seed=seed), rows)
        from_store = build_report(store)
    assert from_store.paired == build_report(_paired_rows()).paired


def _cell_config(objective: str, seed: int, kind: str = "trained", **train: Any) -> dict[str, Any]:
    """A cell's config as capo.grid.Cell.to_dict writes it (trained cells carry collect and train)."""
    out: dict[str, Any] = {"scenario": "jaywalk", "planner": "idm", "planner_spec": {}, "objective": objective,
                           "seed": seed, "kind": kind,
                           "eval": {"episodes": 40, "seed": 0, "k_learned": 1, "k_oracle": 5}}
    if kind == "trained":
        out["collect"] = {"episodes": 64, "seed": 0, "oracle_k": 5, "frame_stride": 2, "batch_episodes": 64}
        out["train"] = {"epochs": 20, "batch_size": 64, "lr": 1e-3, "holdout": 0.2, "patience": 3, "k": 10,
                        "seed": seed, "select_on": "auto", **train}
    return out


def _protocol_rows() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    rows = _seed_rows((0, 1)) + [_row("idm", "oracle", 0, e, "success") for e in range(40)]
    configs = [_cell_config(obj, s, steps=500, init="pretrained", pretrain_steps=200)
               for obj in ("nll", "cf_max") for s in (0, 1)]
    return rows, configs + [_cell_config("oracle", 0, kind="baseline")]


def test_protocol_states_the_time_saving_options() -> None:
    config = _cell_config("cf_max", 0, steps=200, weight_refresh=0)
    config["eval"]["control_error_every"] = 4
    text = cell_protocol(config)
    assert text["weight_refresh"] == "computed in the first pass, reused after"
    assert text["control_error_every"] == "one step in 4 (t % 4 == 0)"
    assert cell_protocol(_cell_config("cf_max", 0, weight_refresh=3))["weight_refresh"] == \
        "recomputed every 3 passes, reused between"


def test_protocol_in_every_format(tmp_path: Path) -> None:
    rows, configs = _protocol_rows()
    report = build_report(rows, runs=configs)
    p = report.protocol
    assert p is not None
    budget = "500 steps at most (early stopping, patience 3)"  # a best-state rule stops early
    assert p["budget"] == (budget,) and p["start"] == ("pretrained (200 NLL pretraining steps)",)
    assert p["selection"] == ("auto: the best held-out state, on the control error for objectives whose metric is "
                              "the control error, else on the NLL; 20% held out",)
    assert p["seeds"] == ("0", "1") and p["batch_size"] == ("64",) and p["lr"] == ("0.001",)
    assert p["k_train"] == ("10",) and p["test_episodes"] == ("40",)
    assert (p["k_test_learned"], p["k_test_oracle"]) == (("1",), ("5",))
    # stores written before the two options hold neither field: the exact defaults
    assert p["weight_refresh"] == ("recomputed every batch",) and p["control_error_every"] == ("every step",)
    assert report.row("idm", "oracle").kind == "baseline" and report.row("idm", "oracle").protocol == {
        "scenario": "jaywalk", "test_episodes": "40", "test_seed": "0", "k_test_learned": "1", "k_test_oracle": "5",
        "control_error_every": "every step"}
    assert p["scenario"] == ("jaywalk",)  # every format names the scenario
    (oracle,) = [pc for pc in report.paired["idm"] if pc.objective == "oracle"]
    assert oracle.baseline and oracle.seeds == 2  # known a baseline from its config
    md = to_markdown(report)
    for text in (f"| Training budget | {budget} |", "| Start | pretrained (200 NLL pretraining steps) |",
                 "| Selection rule | auto: the best held-out state", "| K at test, oracle | 5 |",
                 "| Training seeds | 0, 1 |", "| Test episodes per cell | 40 |", "| Scenario | jaywalk |"):
        assert text in md, text
    tex = to_latex(report)
    assert rf"Training budget & {budget} \\" in tex and "Start & pretrained (200 NLL pretraining steps)" in tex
    assert "Selection rule & auto: the best held-out state" in tex and r"Scenario & jaywalk \\" in tex
    by_obj = {r["objective"]: r for r in csv.DictReader(io.StringIO(to_csv(report)))}
    assert by_obj["cf_max"]["protocol_budget"] == budget and by_obj["cf_max"]["protocol_seeds"] == "0, 1"
    assert by_obj["oracle"]["protocol_budget"] == "" and by_obj["oracle"]["protocol_k_test_oracle"] == "5"
    assert {r["protocol_scenario"] for r in by_obj.values()} == {"jaywalk"}
    data = json.loads(json.dumps(to_json(report), allow_nan=False))
    assert data["protocol"]["budget"] == {"label": "Training budget", "values": [budget]}
    assert data["protocol"]["scenario"] == {"label": "Scenario", "values": ["jaywalk"]}
    assert data["tables"]["idm"]["cf_max"]["protocol"]["start"] == "pretrained (200 NLL pretraining steps)"
    from rich.console import Console
    console = Console(file=io.StringIO(), width=200)
    console.print(to_terminal(report))
    text = console.file.getvalue()
    assert "Training budget" in text and "500 steps" in text and "pretrained (200 NLL pretraining steps)" in text
    assert "Scenario" in text and "jaywalk" in text


def test_protocol_of_an_older_store_and_epochs(tmp_path: Path) -> None:
    """Configs without train.steps / init / pretrain_steps: an epoch budget, from scratch."""
    rows, _ = _protocol_rows()
    configs = [_cell_config(obj, s) for obj in ("nll", "cf_max") for s in (0, 1)]
    configs[1]["train"]["lr"] = 3e-4  # a setting that differs between cells is listed, not hidden
    with ResultStore(tmp_path / "r.sqlite") as store:
        for cfg in configs + [_cell_config("oracle", 0, kind="baseline")]:
            store.finish(cfg, [r for r in rows if r["objective"] == cfg["objective"] and r["seed"] == cfg["seed"]])
        report = build_report(store)  # the store's run configs are read too
    p = report.protocol
    assert p is not None and p["budget"] == ("20 epochs at most (early stopping, patience 3)",)
    assert p["start"] == ("scratch",) and p["lr"] == ("0.001", "0.0003")
    assert "| Learning rate | 0.001, 0.0003 |" in to_markdown(report)
    last = build_report(rows, runs=[_cell_config("nll", 0, select_on="last", steps=300)])
    assert last.protocol is not None and last.protocol["budget"] == ("300 steps",)  # exact: no early stopping
    every = build_report(rows, runs=[_cell_config("nll", 0, select_on="last", steps=300, eval_every=50)])
    assert every.protocol is not None
    assert every.protocol["budget"] == ("300 steps (held-out scoring every 50 steps)",)
    assert last.protocol["selection"] == ("last: the final state (held-out frames score the learning curve only); "
                                          "20% held out",)
    assert report.row("idm", "nll").protocol["lr"] == "0.001, 0.0003"


def test_protocol_of_real_grid_cells() -> None:
    from capo.grid import load_grid_config
    from capo.grid.cells import make_cell

    cfg = load_grid_config("smoke")
    cell = make_cell(cfg, "idm", "cf_max", 0).to_dict()
    rows = [_row("idm", "cf_max", 0, e, "success") for e in range(3)]
    report = build_report(rows, runs=[{"config": cell}])  # store run dicts carry the config
    assert report.protocol is not None and report.protocol["batch_size"] == (str(cfg.train.batch_size),)
    assert report.protocol["test_episodes"] == (str(cfg.eval.episodes),)
    assert report.protocol["start"][0] in ("scratch",) or report.protocol["start"][0].startswith("pretrained")


def test_without_run_configs_the_protocol_says_so() -> None:
    report = build_report(_seed_rows((0,)))
    assert report.protocol is None
    assert "not recorded" in to_markdown(report) and to_json(report)["protocol"] is None
    assert "| Scenario | jaywalk |" in to_markdown(report)  # from the episode rows


def test_plots_written(tmp_path: Path) -> None:
    from capo.report.plots import wilson_interval, write_plots

    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0 < hi < 0.2
    paths = write_plots(build_report(_ranked_rows() + _paired_rows()), tmp_path / "plots")
    assert [p.name for p in paths] == ["outcomes.png", "metrics.png", "ade_vs_control_error.png",
                                      "collisions_vs_speed.png"]
    for p in paths:
        assert p.suffix == ".png" and p.stat().st_size > 1000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- the metric table in the store and the report --------------------------------------------

_OLD_EPISODES = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE runs (cell_hash TEXT PRIMARY KEY, scenario TEXT NOT NULL, planner TEXT NOT NULL,
    objective TEXT NOT NULL, seed INTEGER NOT NULL, config_json TEXT NOT NULL, status TEXT NOT NULL,
    started_at TEXT, finished_at TEXT, wall_s REAL, versions_json TEXT, error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0);
CREATE TABLE episodes (cell_hash TEXT NOT NULL REFERENCES runs(cell_hash), episode_seed INTEGER NOT NULL,
    outcome TEXT NOT NULL, steps INTEGER, distance REAL, speed REAL, jerk REAL, ade REAL, fde REAL,
    control_error REAL, planner_fallbacks INTEGER NOT NULL DEFAULT 0,
    prediction_fallbacks INTEGER NOT NULL DEFAULT 0, PRIMARY KEY (cell_hash, episode_seed));
INSERT INTO meta VALUES ('schema_version', '1');
"""


def test_store_written_before_planner_ms_still_opens(tmp_path: Path) -> None:
    """A store from before the planner_ms metric gains its column on open; old rows read NaN."""
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    con.executescript(_OLD_EPISODES)
    cfg = _cfg()
    con.execute("INSERT INTO runs (cell_hash, scenario, planner, objective, seed, config_json, status) "
                "VALUES (?, 'jaywalk', 'idm', 'nll', 0, ?, 'done')", (cell_hash(cfg), json.dumps(cfg)))
    con.execute("INSERT INTO episodes (cell_hash, episode_seed, outcome, steps, distance, speed, jerk, ade, fde, "
                "control_error) VALUES (?, 0, 'success', 10, 50.0, 5.0, 1.0, 2.0, 3.0, 0.5)", (cell_hash(cfg),))
    con.commit()
    con.close()
    before = db.read_bytes()
    with ResultStore(db, read_only=True) as store:  # a reader adds no column: the missing one reads NaN
        (old,) = store.episodes()
        assert old["speed"] == 5.0 and old["planner_fallbacks"] == 0 and math.isnan(old["planner_ms"])
        assert store.diagnostics() == {}  # a store from before the diagnose stage has no such table
    assert db.read_bytes() == before
    with ResultStore(db) as store:
        (old,) = store.episodes()
        assert old["speed"] == 5.0 and old["planner_fallbacks"] == 0 and math.isnan(old["planner_ms"])
        store.finish(_cfg(objective="cf_max"), [_episode(0, planner_ms=1.5)])
        assert [r["planner_ms"] for r in store.episodes(objective="cf_max")] == [1.5]
        report = build_report(store)
    assert report.row("idm", "nll").summary["planner_ms"] != report.row("idm", "nll").summary["planner_ms"]  # NaN
    assert report.row("idm", "cf_max").summary["planner_ms"] == 1.5


def test_a_reader_leaves_a_committed_store_byte_identical(tmp_path: Path) -> None:
    """Reports and `capo table` open the store read-only: a committed file (rollback journal) stays as it is."""
    from capo.cli import main

    path = tmp_path / "results.sqlite"
    with ResultStore(path) as store:
        for obj in ("nll", "cf_max"):
            store.finish(_cfg(objective=obj), [_episode(e, "collision" if e < 2 else "success") for e in range(6)],
                         train_log=[{"epoch": 1, "loss": 1.0}])
    con = sqlite3.connect(path)
    con.execute("PRAGMA journal_mode=DELETE")  # as git holds a store: no WAL flag in its header
    con.close()
    before = path.read_bytes()
    with ResultStore(path, read_only=True) as store:
        report = build_report(store)
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store.mark_failed(_cfg(objective="cf_mean"), "a reader cannot write")
    assert report.row("idm", "cf_max") is not None and report.protocol is not None
    assert main(["table", str(tmp_path), "--format", "json"]) == 0 and main(["plot", str(tmp_path)]) == 0
    assert path.read_bytes() == before
    with pytest.raises(FileNotFoundError, match="no result store"):
        ResultStore(tmp_path / "missing.sqlite", read_only=True)


def test_planner_time_is_shown_not_ranked() -> None:
    rows = [_row("idm", obj, 0, e, "success", planner_ms=ms) for obj, ms in (("nll", 2.0), ("cf_max", 1.0))
            for e in range(4)]
    report = build_report(rows)
    md = to_markdown(report)
    header = next(ln for ln in md.splitlines() if ln.startswith("| Predictive Model"))
    assert "Planner (ms/step)" in header  # the planner table's header
    assert _md_line(md, "R2P2 Weight_pik")[-1] == "1.00 ± 0.000"  # shown, never bold: a timing
    assert "planner_ms" not in ranks(report, "idm")["cf_max"]
    assert "Planner (ms/step)" in to_latex(report)
    by_obj = {r["objective"]: r for r in csv.DictReader(io.StringIO(to_csv(report)))}
    assert float(by_obj["nll"]["planner_ms"]) == 2.0 and "planner_ms_se" in by_obj["nll"]
    assert to_json(report)["tables"]["idm"]["cf_max"]["planner_ms"] == 1.0


def test_plot_intervals_are_clustered_by_episode() -> None:
    from capo.report.plots import _point, effective_n, wilson_interval

    one, three = build_report(_seed_rows((0,))), build_report(_seed_rows((0, 1, 2)))
    for name in ("success_rate", "collisions", "speed"):
        from capo.metrics import METRICS

        a, b = _point(one, "idm", "nll", METRICS[name]), _point(three, "idm", "nll", METRICS[name])
        assert a is not None and b == pytest.approx(a), name  # duplicated seeds: the same interval
    # one seed, one row per episode: the effective n is the number of episodes, the plain Wilson interval
    p = one.row("idm", "nll").summary["success_rate"] / 100
    se = one.row("idm", "nll").summary["success_rate_se"] / 100
    assert effective_n(p, se, 40, 40) == pytest.approx(39)  # the clustered SE has ddof=1: p(1-p)/(E-1)
    assert effective_n(0.0, 0.0, 120, 40) == 40.0  # no spread: the episodes are the units
    lo, hi = wilson_interval(0.25 * 40, 40)
    assert lo < 0.25 < hi
