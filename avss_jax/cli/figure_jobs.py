"""The figures of `avss run` as `(figure, arguments, axes)` jobs: `figure` names one of
`cli.plotting.FIGURES`, drawn by `cli.plotting.draw` in this process or by the figure workers
(`cli.figure_workers`). Standard library only: the command builds and pickles the jobs without
importing matplotlib.
"""

from __future__ import annotations

import os


def controller_figure_job(fig_dir, t, y_ref, name, y) -> tuple[str, tuple, float]:
    """`travel_NAME.png`, one controller's travel (Figs 6, 7), as a `(figure, arguments, axes)`
    job of `cli.plotting` (`figure` names one of `cli.plotting.FIGURES`)."""
    path = os.path.join(fig_dir, f"travel_{name}.png")
    return ("travel_figure", (t, y_ref, {name: y}, path, f"Suspension travel: {name}"), 1.0)


def summary_figure_jobs(
    fig_dir, t, w, y_ref, ys, us, u_max, dys=None, rel=None
) -> list[tuple[str, tuple, float]]:
    """The figures of all controllers: road (Fig. 3), travel (Figs 6, 7), control (Figs 8, 9),
    and, with an ensemble (`dys`: each controller's travel change under its first member's
    plant, perturbed by `rel`), the chaos figure."""
    jobs = [
        ("road_figure", (t, w, os.path.join(fig_dir, "road.png")), 1.0),
        ("travel_figure", (t, y_ref, ys, os.path.join(fig_dir, "travel.png")), 1.0),
        # stacked axes cost ~0.6 of a figure each (measured)
        ("control_figure", (t, us, u_max, os.path.join(fig_dir, "control.png")), 0.6 * len(us) + 0.6),
    ]
    if dys:
        jobs.append(("chaos_figure", (t, dys, rel, os.path.join(fig_dir, "chaos.png")), 1.0))
    return jobs


def run_figure_jobs(
    fig_dir, t, w, y_ref, ys, us, u_max, dys=None, rel=None
) -> list[tuple[str, tuple, float]]:
    """Every figure of `avss run`."""
    jobs = summary_figure_jobs(fig_dir, t, w, y_ref, ys, us, u_max, dys, rel)
    return jobs + [controller_figure_job(fig_dir, t, y_ref, n, y) for n, y in ys.items()]
