"""The `landmarks` study on bundled case 1: its rows, and a report rebuilt from them alone."""
import re

import pytest

from lungbench.harness.io.results import read_table
from lungbench.harness.run.studies import experiment, load_config


@pytest.mark.slow  # the smoke study on case 1: two methods on both lungs
def test_landmarks_study_smoke_rows_and_report(tmp_path):
    study = experiment("landmarks")
    cfg = load_config("landmarks", smoke=True)
    assert cfg["cases"] == ["case1"]
    cfg["methods"] = [{"method": "southwell", "params": {"solver": "cg"}}]
    cfg["deep_cases"] = ["case1"]  # the deep-breath check too (off in the smoke config)
    cfg["given_ei_cases"] = ["case1"]  # and the cavity reference given each lung's EI surface
    study.run(cfg, tmp_path)
    tre = read_table(tmp_path / "tre.csv")
    given = tre[tre.given.fillna("") == "EI surface"]
    tre = tre[tre.given.fillna("") == ""]
    assert set(tre.method) == {"zero_motion", "uniform_scaling", "affine_fit", "southwell"}
    assert len(tre) == 2 * 4 and set(tre.lung) == {"right", "left"}
    # given the EI surface: the cavity reference, harmonic and own interior, on both lungs; it
    # lands on the measured surface, so it beats the zero-motion baseline clearly
    assert set(given.variant) == {"fem[loading=cavity] given EI"} and len(given) == 2 * 2
    assert set(given.interior) == {"harmonic", "own"} and not given.label.str.contains("/").any()  # no path
    zero = tre[tre.method == "zero_motion"].set_index("lung").tre_mean_mm
    assert (given[given.interior == "harmonic"].set_index("lung").tre_mean_mm < 0.5 * zero).all()
    figures = tmp_path / "figures"
    text = study.report(tmp_path, figures)
    # zero motion pooled over both lungs: DIR-Lab's published mean displacement of case 1, 3.89 mm
    assert re.search(r"\| zero_motion\s+\|\s+3\.89 \|", text)
    assert "affine" in text and "in-sample floor" in text and "landmark envelopes" in text
    assert (figures / "landmarks_tre_dirlab300.png").stat().st_size > 1000
    assert text == study.report(tmp_path, figures)
    # the deep breath on both real lungs: a flipped triangle is `degraded`, and the report names
    # every run that is not ok with its reason
    deep = read_table(tmp_path / "deep.csv")
    assert len(deep) == 2 and set(deep.lung) == {"right", "left"} and (deep.dV_asked_ml == 1500.0).all()
    assert ((deep.status == "degraded") == (deep.max_flipped_triangles > 0)).all()
    for r in deep[deep.status != "ok"].itertuples():
        assert f"`{r.variant}` on {r.case} {r.lung}: {r.status} ({r.reason})" in text
    assert "flipped triangles (max)" in text
    assert "**Given the EI surface, mean TRE (mm), landmark set `dirlab300`**" in text
    assert re.search(r"\| fem\[loading=cavity\] given EI \(harmonic\) +\| +\d\.\d\d \|", text)
    vectors = read_table(tmp_path / "vectors.csv")  # the landmark viewer's rows: 300 landmarks a method
    assert len(vectors) == 300 * 4 and "report.html` shows DIR-Lab 1 (300 landmarks)" in text


@pytest.mark.slow  # the study twice on case 1 (two cheap methods, their deep breaths), once on 2 processes
def test_landmarks_study_on_two_workers_writes_the_same_files(tmp_path):
    study = experiment("landmarks")
    cfg = load_config("landmarks", smoke=True)
    cfg.update(methods=[{"method": "southwell", "params": {"solver": "cg"}}, {"method": "nurbs"}],
               deep_cases=["case1"])
    written = []
    for workers in (1, 2):
        out = tmp_path / f"workers{workers}"
        study.run({**cfg, "workers": workers}, out)
        written.append({name: (out / name).read_bytes() for name in ("tre.csv", "deep.csv", "vectors.csv")})
    assert written[0] == written[1]
    assert written[0]["deep.csv"].count(b"DIR-Lab 1") == 4  # both methods' deep breath on both lungs


def test_missing_cases_write_a_row_that_says_why(tmp_path):
    study = experiment("landmarks")
    cfg = load_config("landmarks", smoke=True)
    cfg["cases"] = [str(tmp_path / "nowhere")]
    study.run(cfg, tmp_path)
    assert read_table(tmp_path / "tre.csv").status.tolist() == ["skipped"]
    assert "not found" in study.report(tmp_path, tmp_path / "figures")
