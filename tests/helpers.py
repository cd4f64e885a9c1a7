"""Small helpers shared by tests (they live in app.console.harness, which the benchmarks use
too)."""

from app.console.harness import serve_process, wait_for

__all__ = ["serve_process", "wait_for"]
