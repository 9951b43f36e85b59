"""The figures a person reads: nothing cut off, no legend over the data, labelled histograms, and a bounded
histogram's last bin drawn full (issue 13's list). Read from the figure objects canloop saved (tests/conftest.py)."""

from __future__ import annotations

import numpy as np
import pytest

from canloop.cli.app import main


def _inside(inner, outer, tol=1.0) -> bool:
    return (inner.x0 >= outer.x0 - tol and inner.y0 >= outer.y0 - tol and inner.x1 <= outer.x1 + tol
            and inner.y1 <= outer.y1 + tol)


def _check_layout(fig) -> None:
    """Every axes' labels and legend lie inside the figure, and no legend overlaps any axes' data area."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.transforms import Bbox

    canvas = FigureCanvasAgg(fig)  # the figure was closed after saving: draw it again, as it was saved
    canvas.draw()
    renderer = canvas.get_renderer()
    page = fig.bbox  # the figure itself, not what bbox_inches="tight" would add to it
    page = Bbox.from_extents(page.x0 - 1, page.y0 - 1, page.x1 + 1, page.y1 + 1)
    for ax in fig.axes:
        for label in (ax.xaxis.label, ax.yaxis.label):
            if label.get_text():
                assert _inside(label.get_window_extent(renderer), page), label.get_text()
        legend = ax.get_legend()
        if legend is not None:
            box = legend.get_window_extent(renderer)
            assert _inside(box, page), legend.texts[0].get_text()
            for other in fig.axes:
                assert not box.overlaps(other.get_window_extent(renderer)), (legend.texts[0].get_text(), other)


def test_sim_and_replay_figures_keep_labels_in_and_legends_off_the_data(tmp_path, saved_figures, capsys):
    from canloop.analysis.replay import write_plots
    from canloop.recording.mcapfile import read_recording

    record = tmp_path / "sim.mcap"
    assert main(["sim", "--plots", str(tmp_path), "--record", str(record)]) == 0
    write_plots(read_recording(record), tmp_path / "replay")
    for name in ("sim_model2_rd100_seed0.png", "replay_signals.png", "replay_delays.png"):
        _check_layout(saved_figures[name])
    delays = saved_figures["replay_delays.png"]
    assert delays.axes[0].get_xlabel() == "sample k"  # the label that used to be cut off


def test_histograms_are_labelled_and_a_bounded_last_bin_is_full(tmp_path, saved_figures, capsys):
    assert main(["sequences", "--plots", str(tmp_path)]) == 0
    fig = saved_figures["delay_sequences.png"]
    axes = np.array(fig.axes).reshape(-1, 2)
    _check_layout(fig)
    for _run_ax, hist_ax in axes:
        assert hist_ax.get_ylabel() == "density (1/ms)"
    rd75 = axes[0][1]
    edges = [p.get_x() for p in rd75.patches] + [rd75.patches[-1].get_x() + rd75.patches[-1].get_width()]
    assert edges[-1] == pytest.approx(0.75 * 330.0)  # the bins end at rd75's bound, 0.75 h
    heights = np.array([p.get_height() for p in rd75.patches])
    # uniform on [0, 247.5 ms]: density 1/247.5 per ms in every bin, the last as full as the rest (it was half)
    assert heights[-1] == pytest.approx(1 / 247.5, rel=0.15) and heights.min() > 0.8 / 247.5
