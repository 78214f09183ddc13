"""The ablation's verdict reads the held-out probe errors only, never the full-field L2."""

from __future__ import annotations

import csv

from pipeline import ablation


def row(method, heldout, l2):
    return {"method": method, "iterations": 10, "wall_s": 1.0, "l2_u_z": l2, "l2_eps_s": l2, "l2_theta_s": l2,
            "heldout_u_x": heldout, "heldout_u_z": heldout, "heldout_eps_s": heldout, "heldout_theta_s": heldout,
            "heldout_geomean": heldout, "final_loss_physics": 1e-4, "final_loss_data": 1e-4}


def test_verdict_follows_the_held_out_errors_against_the_full_field(tmp_path):
    rows = [row("fast", 0.10, 0.05),
            row("fast+a", 0.12, 0.01),    # far better full field, worse held out: hurts
            row("fast+b", 0.08, 0.20),    # worse full field, better held out: helps
            row("fast+c", 0.105, 0.05)]   # within the 10 % margin
    ablation.verdicts(rows)
    assert [r["verdict"] for r in rows] == ["baseline", "hurts (+20 %)", "helps (-20 %)", "no clear change (+5 %)"]
    csv_path, md_path = ablation.write_tables(rows, tmp_path, "toy", "python -m pipeline.ablation", 10,
                                              "heights8", 0)
    with open(csv_path) as stream:
        read = list(csv.DictReader(stream))
    assert [r["method"] for r in read] == ["fast", "fast+a", "fast+b", "fast+c"]
    assert list(read[0])[:6] == ["method", "iterations", "wall_s", "l2_u_z", "l2_eps_s", "l2_theta_s"]
    assert "decided by `heldout_geomean` only" in md_path.read_text()
