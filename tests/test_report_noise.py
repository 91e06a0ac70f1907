"""The noise section of report.md and the noise figure (report/noise.py)."""

from matplotlib.figure import Figure

from koopman_uq.report.noise import noise_markdown, plot_noise

RECORD = {"sigma": 0.02, "n_centers": 20, "n_train": 60, "n_steps": 100, "n_calibration": 40,
          "n_evaluation": 40, "level": 0.95,
          "fits": {"lstsq": {"rmse_from_clean_x0": 0.1, "spectral_radius": 0.99999},
                   "tls": {"rmse_from_clean_x0": None, "spectral_radius": 2.9}},
          "tubes": {"calibrated with the declared noise": {"path_coverage": 0.94, "step_coverage_min": 0.96,
                                                           "median_ratio": 4.2, "error": None}}}


def test_noise_markdown_follows_the_record():
    text = "\n".join(noise_markdown(RECORD))
    assert "sigma = 0.020" in text and "| lstsq | 0.100 | 0.999990 |" in text
    assert "| calibrated with the declared noise | 0.940 | 0.960 | 4.200 |" in text
    assert "predicted worse than least squares" in text
    better = {**RECORD, "fits": {"lstsq": {"rmse_from_clean_x0": 0.2, "spectral_radius": 1.0},
                                 "tls": {"rmse_from_clean_x0": 0.1, "spectral_radius": 1.0}}}
    assert "at least as well" in "\n".join(noise_markdown(better))
    assert noise_markdown(None) == []
    assert "failed: boom" in "\n".join(noise_markdown({"error": "boom"}))


def test_plot_noise_returns_a_figure():
    rows = [{"sigma": s, "method": m, "path_coverage": c, "median_ratio": r, "level": 0.95}
            for s, m, c, r in [(0, "a", 0.96, 4.0), (0.02, "a", 0.95, 3.5), (0, "b", 0.5, None)]]
    fig = plot_noise(rows)
    assert isinstance(fig, Figure) and len(fig.axes) == 2
