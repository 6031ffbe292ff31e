"""The `accuracy` study on two small meshes: the same tables whether its steps run here or on two
worker processes, and the bar moved by every run either way."""
import pytest

from lungbench.harness.run.studies import experiment, load_config


class Bar:
    def __init__(self):
        self.n, self.texts = 0, []

    def update(self, k=1):
        self.n += k

    def set_postfix_str(self, text, refresh=True):
        self.texts.append(text)


@pytest.mark.slow  # the study twice: fem references and southwell on two 255-vertex meshes
def test_accuracy_on_two_workers_writes_the_same_tables(tmp_path):
    study = experiment("accuracy")
    cfg = load_config("accuracy", smoke=True)
    cfg.update(meshes=["anatomical:255", "phantom:255"], methods=[{"method": "southwell", "params": {"solver": "cg"}}],
               references=[{"method": "fem", "params": {"loading": "cavity"}, "variants": [{"poisson": 0.3}]},
                           {"method": "fem", "params": {"loading": "traction"}, "variants": [{"poisson": 0.3}]}])
    written, bars = [], []
    for workers in (1, 2):
        out, bar = tmp_path / f"workers{workers}", Bar()
        study.run({**cfg, "workers": workers}, out, progress=bar)
        bars.append(bar)
        # the time columns are each run's own prepare and frames: left out of the comparison
        text = (out / "summary.csv").read_text().splitlines()
        header = text[0].split(",")
        keep = [i for i, name in enumerate(header) if name not in ("prepare_s", "frame_median_s")]
        written.append(([",".join(row.split(",")[i] for i in keep) for row in text],
                        (out / "reference_spread.csv").read_bytes()))
    assert written[0] == written[1]
    assert bars[0].n == bars[1].n == study.steps(cfg)  # every run moved the bar, from the workers too
    assert any("southwell" in t for t in bars[1].texts)  # and named the work in progress
