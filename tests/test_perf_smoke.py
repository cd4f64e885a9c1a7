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


def test_perf_idle_connections_runs_end_to_end_for_a_moment() -> None:
    """``perf --serve --idle-connections``'s plumbing with a small flood: the holders keep
    their sockets open (reopening what the server closes), the token holder's requests and
    E-STOPs are answered and counted. Its timings are for the benchmark, not for a test."""
    from app.perf.idle_flood import idle_flood_benchmark

    res = idle_flood_benchmark(connections=400, seconds=2.0)
    assert res["flood_at_end_held"] == 400 and res["flood_at_end_opened"] >= 400
    for name in ("health", "fresh", "page", "estop"):
        assert res[f"{name}_failed"] == 0 and res[f"{name}_median_ms"] > 0
    assert res["internal_errors"] == 0 and res["serve_log_lines"] < 20
