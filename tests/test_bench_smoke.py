"""The smoke bench end to end: every expected table and figure lands in the report."""
import re
import subprocess
import sys


def test_smoke_bench_end_to_end(tmp_path):
    out = tmp_path / "smoke"
    p = subprocess.run([sys.executable, "-m", "lungbench", "bench", "--smoke", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    report = (out / "REPORT.md").read_text()
    for heading in ["Table 3", "Operations per vertex", "Frame rate", "Rest and inhaled", "The stiffness claim",
                    "### Solvers", "throughput", "Resolution dependence", "Cost as ρ → 1",
                    "Uniform stiffness scale", "A stiff tumour", "git_sha"]:
        assert heading in report, heading
    for fig in re.findall(r"\]\((figures/[^)]+\.png)\)", report):
        assert (out / fig).stat().st_size > 1000, fig
    assert len(re.findall(r"\]\((figures/[^)]+\.png)\)", report)) >= 6
    # the report is rebuilt from saved rows alone
    (out / "REPORT.md").unlink()
    p = subprocess.run([sys.executable, "-m", "lungbench", "report", str(out)], capture_output=True, text=True)
    assert p.returncode == 0 and (out / "REPORT.md").read_text() == report
