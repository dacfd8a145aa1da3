"""rbadv.bench.harness: a benchmark's JSON written atomically, then its PNG beside it."""
from __future__ import annotations

import json

import pytest

from rbadv.bench.harness import write_json_and_png


def test_json_then_png_beside_it(tmp_path):
    seen = []

    def plot(result, png):
        assert json.loads((tmp_path / "out" / "r.json").read_text()) == result  # the JSON is already there
        png.write_bytes(b"png")
        seen.append(png)

    j, p = write_json_and_png(tmp_path / "out" / "r.json", dict(a=1, b=[0.5]), plot, indent=2)
    assert (j, p) == (tmp_path / "out" / "r.json", tmp_path / "out" / "r.png") and seen == [p]
    assert j.read_text() == json.dumps(dict(a=1, b=[0.5]), indent=2)


def test_nan_is_refused_and_nothing_is_written(tmp_path):
    with pytest.raises(ValueError):
        write_json_and_png(tmp_path / "r.json", dict(a=float("nan")), lambda r, p: pytest.fail("plotted"))
    assert list(tmp_path.iterdir()) == []


def test_bench_peers_refuses_an_unknown_peer_in_one_line(capsys):
    """``--peers rbadv,...`` without ``--merge`` was a KeyError traceback after rbadv's rows; it is
    refused before anything runs (issue 34)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "bench_peers.py"
    spec = importlib.util.spec_from_file_location("bench_peers", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--peers", "rbadv,torch_diffsim", "--json", "/nonexistent/x.json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--peers: rbadv not a peer" in err[0] and "--merge" in err[0]
    assert mod.main(["--peers", "bullet", "--json", "/nonexistent/x.json"]) == 2
