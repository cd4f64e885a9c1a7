"""``microneuro perf --serve``'s plumbing, once: it drives its own Chromium (Playwright's sync
API allows one instance per thread, so this is not in test_browser.py, whose pages share a
module-wide browser)."""

from __future__ import annotations


def test_perf_serve_runs_end_to_end_for_a_moment() -> None:
    """The benchmark's plumbing (the console as its own process, a page steering it, the
    figures read back); its numbers are for `microneuro perf --serve`, not for a test."""
    from app.perf.serve_section import serve_benchmark

    res = serve_benchmark(seconds=6.0, clients=1, scene=False)  # the page without its iframe
    assert res["loop_hz"] > 0 and res["internal_errors"] == 0 and res["missed_pct"] < 100
    # with two CPU hogs beside it a software-rendering Chromium page may take minutes to
    # claim the lease and steer (docs/console.md, "Open finding"): the benchmark reports that
    # (``operator_in_control``, ``teleop_commands_accepted``); when it got control, its frames
    # and the scene's rate were read back
    if res["operator_in_control"]:
        assert res["operator_frames_since_load"] > 0 and res["scene_hz_median"] > 0
