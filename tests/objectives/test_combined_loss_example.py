"""examples/combined_loss.py (the README's example) runs and prints the loss_* entries and their sum."""

import runpy
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "combined_loss.py"


def test_example_prints_the_terms_and_their_sum(capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the example finds its config from its own location
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    rows = dict(line.split() for line in capsys.readouterr().out.strip().splitlines())
    terms = {k: float(v) for k, v in rows.items() if k.startswith("loss_")}
    assert set(terms) == {"loss_off", "loss_off_im", "loss_im", "loss_sim", "loss_map", "loss_map_future"}
    assert float(rows["total"]) == pytest.approx(sum(terms.values()), abs=5e-4)  # printed to 4 decimals
