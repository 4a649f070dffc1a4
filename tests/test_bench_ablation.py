"""bench.ablation: Table 2 rows come from the right variant's report and refinement."""

import json

import pytest

from bench.ablation import ablation_table, main


def _report(value: float, frames: int = 10, real: bool = True) -> dict:
    def rep(v: float) -> dict:
        ap = {"AP40": [v, v + 0.5, v + 0.25]}
        return {"Car": {d: {"bev": ap, "3d": ap, "bbox": ap} for d in ("loose", "strict")}}

    def real_rep(v: float) -> dict:
        return {"car_2d_ap40_0.7": [0, v, 0], "car_bev_ap40_0.5": [0, v, 0], "fp_per_frame": v}

    out = {"frames": frames, "refinement_off": rep(value), "refinement_on": rep(value + 100)}
    out["real"] = {"off": real_rep(value), "on": real_rep(value + 100)} if real else None
    return out


def test_rows_take_each_variant_and_refinement_from_its_report():
    lines = ablation_table(_report(1.0), _report(2.0, real=False), _report(3.0)).splitlines()
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in lines[2:]}
    assert rows["Baseline"][:3] == ["1.00", "1.50", "1.25"] and rows["Baseline"][-1] == "1.00 |"
    assert rows["+sigma"][1] == "2.50" and rows["+sigma"][-3:] == ["", "", " |"]
    assert rows["MonoPair, refinement off"][0] == "3.00"
    assert rows["MonoPair, refinement on"][0] == "103.00"
    assert rows["MonoPair, refinement on"][-1] == "103.00 |"


def test_reports_over_different_frames_are_refused(tmp_path, capsys):
    paths = []
    for name, frames in (("b", 10), ("s", 10), ("m", 12)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(_report(1.0, frames)))
    argv = ["--baseline", str(paths[0]), "--sigma", str(paths[1]), "--monopair", str(paths[2])]
    with pytest.raises(SystemExit):
        main(argv)
    assert "different frame counts" in capsys.readouterr().err
