"""The calibration sweep machinery: the FEM disk cache, the resumable dask sweep, ``opsim
calibrate``.

The sweep tests run on real dask clusters of worker processes (one started by ``run_sweep``
itself, one shared module fixture reached through ``scheduler=``). Workers are separate
processes, so what they computed is counted with marker files, not in memory. The functions
they run are defined at the top level of this module (the workers import it by name).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from opsim import cli
from opsim.calibration import sweep
from opsim.calibration.cache import DiskCache, canonical_json, default_directory, key_hash
from opsim.commands import calibrate


# --------------------------------------------------------------------------- worker functions
def square(case, marker_dir=None):
    """x², after ``case["sleep"]`` s; raises for ``case["fail"]``; leaves a marker per call."""
    if marker_dir is not None:
        (Path(marker_dir) / f"{case['x']}-{uuid.uuid4().hex}").touch()
    time.sleep(case.get("sleep", 0.0))
    if case.get("fail"):
        raise RuntimeError(f"bad case {case['x']}")
    return {"y": case["x"] ** 2, "array": np.arange(2.0) * case["x"]}


def calls(marker_dir) -> dict:
    """How many times each x was computed."""
    out: dict = {}
    for p in Path(marker_dir).iterdir():
        x = int(p.name.split("-")[0])
        out[x] = out.get(x, 0) + 1
    return out


MEAS = ("gravity_deflection", "tip_deflection", "twist_rotation", "E_eff", "frequency_hz")


def fake_evaluate(case, cache_dir=None):
    """Stands in for opsim.calibration.study.evaluate_case: the same result layout, values
    made up from (E, ν) so that the errors are known; a marker in ``cache_dir`` per call."""
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        (Path(cache_dir) / f"0-{uuid.uuid4().hex}").touch()
    E, nu = case["E"], case["nu"]
    if E > 1e9:
        raise ValueError("E too large for the stand-in")
    fem = {m: (i + 1) * 1e3 / E for i, m in enumerate(MEAS)}
    fem["E_eff"], fem["frequency_hz"], fem["nu_eff"] = E, 0.1 * math.sqrt(E), nu
    rel = 0.01 * (1 + nu) * math.log10(E)  # 4 % .. 9.8 % for the test cases
    op = {m: v * (1 + rel) for m, v in fem.items()}
    op["nu_eff"] = nu + 0.001
    err = {m: op[m] / fem[m] - 1 for m in MEAS}
    err["nu_eff"] = op["nu_eff"] - fem["nu_eff"]
    return {"case": case, "op": op, "fem": fem, "error": err, "op_seconds": 0.1, "fem_seconds": 0.2}


@pytest.fixture(scope="module")
def scheduler():
    """A two-worker cluster shared by the tests that pass ``scheduler=``."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        yield cluster.scheduler_address


# --------------------------------------------------------------------------- DiskCache
def test_cache_round_trip_and_no_recompute_on_hit(tmp_path):
    cache = DiskCache(tmp_path)
    key = {"E": 1e6, "nu": 0.3, "counts": (24, 4, 4), "density": np.float64(1000.0)}
    assert cache.get(key) is None
    assert (cache.hits, cache.misses) == (0, 1)
    value = {"tip": 0.0123, "freqs": np.array([1.5, 2.5]), "n": np.int64(3)}
    n_calls = []

    def compute():
        n_calls.append(1)
        return value

    first = cache.get_or_compute(key, compute)
    assert first == {"tip": 0.0123, "freqs": [1.5, 2.5], "n": 3}
    # the same key with its entries in another order and as plain types: a hit, not computed
    same = {"density": 1000.0, "counts": [24, 4, 4], "nu": 0.3, "E": 1e6}
    assert cache.get_or_compute(same, compute) == first
    assert cache.get(same) == first
    assert len(n_calls) == 1
    assert (cache.hits, cache.misses) == (2, 2)
    # a fresh object (another process, a later run) reads it from disk
    other = DiskCache(tmp_path)
    assert other.get(key) == first and other.hits == 1
    # one file, no leftovers of the atomic write
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert files == [cache.path_for(key)]
    assert json.loads(files[0].read_text())["value"] == first


def test_cache_keys_are_exact():
    assert canonical_json({"b": 0.1, "a": 1}) == '{"a":1,"b":0.1}'
    assert key_hash({"x": 0.1}) != key_hash({"x": np.nextafter(0.1, 1.0)})
    assert key_hash({"x": 1}) != key_hash({"x": 1.0})  # types are part of the key
    assert key_hash({"x": (1, 2)}) == key_hash({"x": [1, 2]})
    with pytest.raises(ValueError, match="NaN"):
        key_hash({"x": float("nan")})
    with pytest.raises(TypeError):
        key_hash({"x": object()})


def test_cache_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    cache = DiskCache(tmp_path)

    def crash(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        cache.put({"k": 1}, {"v": 1})
    monkeypatch.undo()
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
    assert cache.get({"k": 1}) is None
    # a value that cannot be stored fails before anything is written
    with pytest.raises(TypeError):
        cache.put({"k": 1}, {"v": object()})
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
    # a damaged entry is a miss, and is recomputed
    cache.put({"k": 1}, {"v": 1})
    cache.path_for({"k": 1}).write_text('{"key": {"k": 1}, "val')
    assert cache.get({"k": 1}) is None
    assert cache.get_or_compute({"k": 1}, lambda: {"v": 2}) == {"v": 2}
    assert DiskCache(tmp_path).get({"k": 1}) == {"v": 2}


def test_cache_default_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("OPSIM_CACHE", str(tmp_path / "c"))
    assert DiskCache().directory == tmp_path / "c"
    monkeypatch.delenv("OPSIM_CACHE")
    assert default_directory() == Path.home() / ".cache" / "opsim" / "fem"


# --------------------------------------------------------------------------- run_sweep
def test_sweep_local_cluster_order_and_failure(tmp_path):
    """Its own LocalCluster of 2 workers; the cases finish out of order, one fails."""
    cases = [{"x": x, "sleep": s, "fail": x == 1} for x, s in zip(range(4), (1.0, 0.6, 0.3, 0))]
    path = tmp_path / "results.jsonl"
    markers = tmp_path / "markers"
    markers.mkdir()
    records = sweep.run_sweep(
        square,
        cases,
        workers=2,
        results_path=path,
        progress=False,
        func_kwargs={"marker_dir": str(markers)},
    )
    assert [r["case"] for r in records] == cases
    assert [r["status"] for r in records] == ["ok", "error", "ok", "ok"]
    assert [r.get("result", {}).get("y") for r in records] == [0, None, 4, 9]
    assert records[3]["result"]["array"] == [0.0, 3.0]
    assert records[1]["error"] == "RuntimeError: bad case 1"
    assert "bad case 1" in records[1]["traceback"]
    lines = [json.loads(s) for s in path.read_text().splitlines()]
    assert sorted(r["key"] for r in lines) == sorted(key_hash(c) for c in cases)
    assert {r["key"]: r for r in lines} == {r["key"]: r for r in records}
    # everything is on file: nothing to compute, so no cluster is even contacted
    again = sweep.run_sweep(
        square,
        cases,
        scheduler="tcp://127.0.0.1:1",
        results_path=path,
        progress=False,
        retry_failed=False,
    )
    assert again == records
    assert calls(markers) == {0: 1, 1: 1, 2: 1, 3: 1}


def test_sweep_interrupted_then_resumed(tmp_path, monkeypatch, scheduler):
    markers = tmp_path / "markers"
    markers.mkdir()
    cases = [{"x": x, "sleep": 0.2} for x in range(6)]
    path = tmp_path / "results.jsonl"
    kw = {"func_kwargs": {"marker_dir": str(markers)}, "progress": False}

    # Ctrl-C after the second result has been written
    real_append = sweep._append_record
    written = []

    def append_then_interrupt(fh, record):
        real_append(fh, record)
        written.append(record["key"])
        if len(written) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_append_record", append_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(square, cases, scheduler=scheduler, results_path=path, **kw)
    monkeypatch.undo()
    kept = sweep.read_records(path)
    assert sorted(kept) == sorted(written) and len(kept) == 2
    # and a crash in the middle of a line
    with open(path, "a", encoding="utf-8") as fh:
        fh.write('{"key": "cut short", "sta')

    records = sweep.run_sweep(square, cases, scheduler=scheduler, results_path=path, **kw)
    assert [r["result"]["y"] for r in records] == [x * x for x in range(6)]
    n = calls(markers)
    done_first = {r["case"]["x"] for r in kept.values()}
    assert all(n[x] == 1 for x in done_first)  # not computed again
    assert set(n) == set(range(6))
    assert len(sweep.read_records(path)) == 6
    assert path.read_text().splitlines()[2] == '{"key": "cut short", "sta'


def test_sweep_unreachable_scheduler_is_a_quick_value_error(tmp_path):
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"tcp://127\.0\.0\.1:1.*omit --scheduler"):
        sweep.run_sweep(
            square,
            [{"x": 1}],
            scheduler="tcp://127.0.0.1:1",
            results_path=tmp_path / "r.jsonl",
            progress=False,
        )
    assert time.perf_counter() - t0 < 15
    with pytest.raises(ValueError, match="workers"):
        sweep.run_sweep(
            square,
            [{"x": 1}],
            scheduler="tcp://127.0.0.1:1",
            workers=2,
            results_path=tmp_path / "r.jsonl",
        )


# --------------------------------------------------------------------------- opsim calibrate
@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--E", "-1e5"], "--E"),
        (["--E", "1e5", "0"], "--E"),
        (["--E", "abc"], "--E"),
        (["--nu", "0.5"], "--nu"),
        (["--nu", "0", "-1"], "--nu"),
        (["--nu", "nan"], "--nu"),
        (["--spacing", "0"], "--spacing"),
        (["--density", "-1"], "--density"),
        (["--counts", "24", "0", "4"], "--counts"),
        (["--counts", "24", "2", "2"], "--counts"),
        (["--counts", "24", "4"], "--counts"),
        (["--group-radius", "0.001"], "--group-radius"),
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers"),
    ],
)
def test_cli_rejects_bad_input_before_any_cluster(argv, option, capsys, monkeypatch, tmp_path):
    def no_sweep(*a, **k):
        raise AssertionError("run_sweep must not be reached")

    monkeypatch.setattr(sweep, "run_sweep", no_sweep)
    with pytest.raises(SystemExit) as exc:
        cli.main(["calibrate", *argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "opsim calibrate: error:" in err and option in err
    assert not (tmp_path / "out").exists()


def test_cli_end_to_end_with_stand_in_study(tmp_path, capsys, monkeypatch, scheduler):
    monkeypatch.setattr(calibrate, "_evaluate_function", lambda: fake_evaluate)
    out, cache = tmp_path / "out", tmp_path / "cache"
    argv = [
        "calibrate",
        "--E",
        "1e4",
        "1e6",
        "--nu",
        "0",
        "0.4",
        "--counts",
        "12",
        "3",
        "3",
        "--scheduler",
        scheduler,
        "--out",
        str(out),
        "--cache",
        str(cache),
        "--no-progress",
    ]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "tip_deflection (m)" in text and "frequency_hz (Hz)" in text and "nu_eff" in text
    assert "+4.00 %" in text  # E = 1e4, nu = 0
    assert re.search(r"^ +nu_eff .* \+0\.001$", text, re.M)  # nu_eff: absolute
    doc = json.loads((out / "calibration.json").read_text())
    assert [(c["case"]["E"], c["case"]["nu"]) for c in doc["cases"]] == [
        (1e4, 0.0),
        (1e6, 0.0),
        (1e4, 0.4),
        (1e6, 0.4),
    ]
    assert doc["cases"][0]["case"] == {
        "E": 1e4,
        "nu": 0.0,
        "density": 1000.0,
        "counts": [12, 3, 3],
        "spacing": 0.01,
        "group_radius": 0.0175,
    }
    s = doc["summary"]
    assert (s["n_cases"], s["n_failed"]) == (4, 0)
    assert s["max_abs_error"]["tip_deflection"] == pytest.approx(0.01 * 1.4 * 6)
    assert s["max_abs_error"]["nu_eff"] == pytest.approx(0.001)
    assert s["worst_case"]["tip_deflection"] == {"E": 1e6, "nu": 0.4}
    assert len((out / "results.jsonl").read_text().splitlines()) == 4
    for name in ("tip_deflection.png", "frequency.png", "errors.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(list(cache.iterdir())) == 4  # one evaluation per case

    # again, as JSON: resumed from results.jsonl, nothing recomputed
    assert cli.main([*argv, "--json", "--no-plots"]) == 0
    assert json.loads(capsys.readouterr().out) == doc
    assert len(list(cache.iterdir())) == 4


def test_cli_reports_a_failed_case_and_keeps_the_others(tmp_path, capsys, monkeypatch, scheduler):
    monkeypatch.setattr(calibrate, "_evaluate_function", lambda: fake_evaluate)
    out = tmp_path / "out"
    argv = [
        "calibrate",
        "--E",
        "1e5",
        "1e10",
        "--nu",
        "0.25",
        "--scheduler",
        scheduler,
        "--out",
        str(out),
        "--no-progress",
        "--no-plots",
    ]
    assert cli.main(argv) == 1
    text = capsys.readouterr().out
    assert "FAILED: ValueError: E too large for the stand-in" in text
    assert "1 case(s) failed" in text
    doc = json.loads((out / "calibration.json").read_text())
    assert [c["case"]["E"] for c in doc["cases"]] == [1e5]
    assert doc["failed"][0]["case"]["E"] == 1e10
    assert doc["failed"][0]["error"] == "ValueError: E too large for the stand-in"
    assert not list(out.glob("*.png"))


def test_plots_average_several_samples(tmp_path):
    from opsim.calibration import plots

    results = [fake_evaluate({"E": E, "nu": 0.25}) for E in (1e4, 1e5, 1e6)]
    twin = fake_evaluate({"E": 1e5, "nu": 0.25})
    twin["op"]["tip_deflection"] *= 1.02
    twin["error"]["tip_deflection"] += 0.02
    fig = plots.comparison_figure([*results, twin], "tip_deflection")
    err_ax = fig.axes[1]
    (bars,) = err_ax.containers
    assert bars.has_yerr
    x, y = bars.lines[0].get_data()
    assert list(x) == [1e4, 1e5, 1e6]
    e = [r["error"]["tip_deflection"] for r in results]
    assert y[1] == pytest.approx(100 * (e[1] + 0.01))
    written = plots.write_plots([*results, twin], tmp_path)
    assert sorted(p.name for p in written) == ["errors.png", "frequency.png", "tip_deflection.png"]


@pytest.mark.slow
def test_cli_end_to_end_with_the_real_study(tmp_path, capsys, scheduler):
    """The smallest bar the calibration accepts, one case, through evaluate_case on a worker
    (about 30 s, nearly all of it FEM). Checks the wiring, not the accuracy (the study's
    own tests do that)."""
    out = tmp_path / "out"
    argv = [
        "calibrate",
        "--E",
        "1e5",
        "--nu",
        "0.25",
        "--counts",
        "6",
        "3",
        "3",
        "--scheduler",
        scheduler,
        "--out",
        str(out),
        "--cache",
        str(tmp_path / "cache"),
        "--no-progress",
        "--no-plots",
        "--json",
    ]
    assert cli.main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["summary"]["n_failed"] == 0 and len(doc["cases"]) == 1
    r = doc["cases"][0]
    assert r["case"]["counts"] == [6, 3, 3]
    for m in MEAS:
        assert r["op"][m] > 0 and r["fem"][m] > 0
        assert r["error"][m] == pytest.approx(r["op"][m] / r["fem"][m] - 1)
    assert r["error"]["nu_eff"] == pytest.approx(r["op"]["nu_eff"] - r["fem"]["nu_eff"])
    assert doc["summary"]["max_abs_error"]["tip_deflection"] == pytest.approx(
        abs(r["error"]["tip_deflection"])
    )
    assert any((tmp_path / "cache").rglob("*.json"))  # the FEM results were cached
