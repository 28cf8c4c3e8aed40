"""figures.py, the one PNG writer of the trainers and the reports, and the log reader they share
(checkpoint.read_log)."""

import io

import pytest
from PIL import Image

from ctdg_train.checkpoint import read_log
from ctdg_train.figures import plt, save_figure
from ctdg_train.offline import EvalLog


def test_read_log_gives_each_column_its_floats(tmp_path):
    (tmp_path / "log.csv").write_text("step,loss\n10,0.5\n20,nan\n")
    (tmp_path / "header.csv").write_text("step,loss\n")
    (tmp_path / "empty.csv").write_text("")
    log = read_log(tmp_path / "log.csv")
    assert log["step"] == [10.0, 20.0] and log["loss"][0] == 0.5 and log["loss"][1] != log["loss"][1]
    # a run killed before its first evaluation still has columns to draw
    assert read_log(tmp_path / "header.csv") == {"step": [], "loss": []}
    assert read_log(tmp_path / "empty.csv") == {}


@pytest.mark.parametrize("last", ["30", "30,abc"])
def test_read_log_refuses_a_row_cut_short_naming_its_line(tmp_path, last):
    (tmp_path / "log.csv").write_text(f"step,loss\n10,0.5\n20,0.4\n{last}")
    with pytest.raises(ValueError, match=r"log.csv, line 4: not a row of 2 numbers"):
        read_log(tmp_path / "log.csv")


def test_save_figure_writes_the_figure_at_its_dpi_and_closes_it(tmp_path):
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1], [1, 0])
    save_figure(fig, tmp_path / "a.png", dpi=50)
    assert Image.open(io.BytesIO((tmp_path / "a.png").read_bytes())).size == (150, 100)
    assert not plt.get_fignums()
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]  # no temporary file left beside it


@pytest.mark.parametrize("evaluations", [0, 3])
def test_a_learners_log_plot_replaces_the_last_one_whole(tmp_path, evaluations):
    (tmp_path / "returns.png").write_bytes(b"an older plot")
    log = EvalLog(tmp_path)
    for k in range(evaluations):
        log.write(step=100 * (k + 1), loss=1.0 / (k + 1), q_mean=-3.0, eval_return_mean=-400.0 + k,
                  eval_return_std=5.0, eval_return_min=-410.0, eval_return_max=-390.0 + k, seconds=1.0)
    log.close("acrobot, d3qn")
    png = (tmp_path / "returns.png").read_bytes()
    assert Image.open(io.BytesIO(png)).size == (700, 600)  # 7 x 6 inches at 100 dpi
    assert not plt.get_fignums()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "returns.png"]
