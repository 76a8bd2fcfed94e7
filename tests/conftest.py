"""What the whole suite shares: a free port, hypothesis profiles, and the CI skip policy.

Hypothesis profiles (``--hypothesis-profile NAME`` or ``HYPOTHESIS_PROFILE=NAME``; ``ci`` by
default when ``CI=true``, ``dev`` otherwise):

- ``dev``: 100 examples per property, hypothesis's defaults otherwise;
- ``ci``: the same number of examples, no deadlines and no too-slow health check, since a
  shared CI machine's timing says nothing about the code; failing examples printed as blobs;
- ``thorough``: 20 times the examples (a soak, e.g. benchmarks/soak_guarantees.sh).

A test that wants more examples than its neighbours asks for a multiple of the profile's,
``@settings(max_examples=3 * settings.default.max_examples)``, so every profile scales it.

Under ``CI=true`` a skipped test fails: a skip there means a missing dependency or a broken
precondition, not a choice. A test that may legitimately skip in CI says why with
``@pytest.mark.allow_skip("...")``, and its skip is listed with that reason at the end.
"""
from __future__ import annotations

import os
import socket
from collections.abc import Generator

import pytest
from hypothesis import HealthCheck, settings

DEV_EXAMPLES = 100

settings.register_profile("dev", max_examples=DEV_EXAMPLES)
settings.register_profile("ci", max_examples=DEV_EXAMPLES, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=20 * DEV_EXAMPLES, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])


def in_ci() -> bool:
    """CI=true, as the CI runner (and most hosted CI services) set it."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1")


# uav-launch streams MAVLink to a ground station's fixed port (127.0.0.1:14550) by default; the
# launchers the tests start inherit this and stream nowhere unless a test gives --gcs a free port.
os.environ.setdefault("UAV_LAUNCH_GCS", "off")

# Loaded at import, before test modules read settings.default; --hypothesis-profile, applied
# later by hypothesis's own plugin, still wins.
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if in_ci() else "dev"))

ALLOW_SKIP_PROPERTY = "allow_skip"
_ALLOWED_SKIPS: list[str] = []  # "nodeid: why (skip reason)", gathered where the reports are logged


def free_udp_port() -> int:
    """A loopback UDP port nobody holds right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` means at most two workers: the machines have two cores, shared."""
    return max(1, min(2, os.cpu_count() or 1))


def _slow_seconds(item: pytest.Item) -> float:
    """The wall-clock time a ``slow`` test is expected to take: ``slow(SECONDS)``, else 30 s."""
    marker = item.get_closest_marker("slow")
    if marker is None:
        return 0.0
    return float(marker.args[0]) if marker.args else 30.0


def _shares_a_fixture(item: pytest.Item) -> bool:
    """Whether the test uses a module- or class-scoped fixture of the suite's own (not a plugin's)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    return any(d.scope in ("module", "class", "package") and d.baseid for defs in info.name2fixturedefs.values() for d in defs)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Schedule for two workers (addopts: -n auto --dist loadgroup --no-loadscope-reorder).

    Modules holding the longest tests go first, each module kept in one piece and in file
    order, so the longest run starts at once; then the unit tests, some of them long
    property searches; the short process tests of tests/sitl and tests/integration last,
    where they fill whichever worker frees first. The tests of a module that share a
    module-scoped fixture run on one worker, so the fixture (a swarm, a launcher run) is
    built once.
    """
    modules: dict[str, float] = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        modules[module] = max(modules.get(module, 0.0), _slow_seconds(item))
        if _shares_a_fixture(item):
            item.add_marker(pytest.mark.xdist_group(module))
    position = {module: i for i, module in enumerate(modules)}

    def order(module: str) -> tuple[float, bool, int]:
        return -modules[module], not module.startswith("tests/unit/"), position[module]

    items.sort(key=lambda item: order(item.nodeid.split("::", 1)[0]))


def _skip_reason(report: pytest.TestReport | pytest.CollectReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2]).removeprefix("Skipped: ")
    return str(longrepr)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """Under CI a skip is a failure, unless the test is marked allow_skip."""
    report = yield
    if not (report.skipped and in_ci()) or hasattr(report, "wasxfail"):
        return report
    reason = _skip_reason(report)
    marker = item.get_closest_marker("allow_skip")
    if marker is not None:
        why = str(marker.args[0] if marker.args else marker.kwargs.get("reason", "(no reason given)"))
        report.user_properties.append((ALLOW_SKIP_PROPERTY, f"{why} ({reason})"))  # travels to the xdist controller
        return report
    report.outcome = "failed"
    report.longrepr = f"skipped under CI=true, which fails (mark the test allow_skip with a reason if it may skip): {reason}"
    return report


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Generator[None, pytest.CollectReport, pytest.CollectReport]:
    """A module that skips itself at import (importorskip) fails under CI as well."""
    report = yield
    if report.skipped and in_ci():
        report.outcome = "failed"
        report.longrepr = f"{collector.nodeid} skipped at collection under CI=true: {_skip_reason(report)}"
    return report


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped:
        _ALLOWED_SKIPS.extend(f"{report.nodeid}: {text}" for key, text in report.user_properties if key == ALLOW_SKIP_PROPERTY)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter, exitstatus: int, config: pytest.Config) -> None:
    if _ALLOWED_SKIPS:
        terminalreporter.section("skips allowed under CI")
        for line in _ALLOWED_SKIPS:
            terminalreporter.line(line)
