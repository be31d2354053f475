"""The device / dtype matrix of the whole suite, in the manner of kornia's test suite.

A test that takes a ``device`` or ``dtype`` argument runs once per selected device and dtype::

    pytest                                  # device cpu; dtypes float32, float64
    pytest --device cuda                    # also: --device cpu,cuda / --device all / --device cpu --device cuda
    pytest --dtype bfloat16,float16         # also: --dtype all

``device`` is a :class:`torch.device`, ``dtype`` a :class:`torch.dtype`. A selected CUDA device that this machine
does not have is a skip, not a failure, so ``--device all`` works anywhere. A test that parametrises ``device`` or
``dtype`` itself (``@pytest.mark.parametrize("dtype", ...)``) keeps its own values, and so does a folder whose
conftest overrides the fixture with one that has its own ``params`` (tests/models' ``device``: cpu and cuda); an
override without ``params`` gets the selected names as ``request.param``.

``tolerance(dtype) -> (rtol, atol)`` (also the fixture ``tolerance``) gives the comparison tolerances of a dtype
for :func:`torch.testing.assert_close`, loose enough for a few rounding steps of that precision.
"""

from __future__ import annotations

import pytest
import torch

#: Device names the ``--device`` option accepts (besides ``all``).
DEVICES = ("cpu", "cuda")
#: dtype names the ``--dtype`` option accepts (besides ``all``).
DTYPES = {
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "float32": torch.float32,
    "float64": torch.float64,
}
DEFAULT_DEVICES = "cpu"
DEFAULT_DTYPES = "float32,float64"

# (rtol, atol) per dtype. The half formats get a few units of their rounding (2^-10 half, 2^-7 bfloat16): their
# results are a handful of roundings off. float32 gets room for the error growth of a small solve (condition
# numbers up to ~1e3 on top of 2^-23); float64 keeps torch.testing's own default, which is far looser than its
# rounding. The absolute parts cover results near 0.
_TOLERANCES = {
    torch.float16: (5e-3, 1e-3),
    torch.bfloat16: (3e-2, 1e-2),
    torch.float32: (1e-4, 1e-5),
    torch.float64: (1e-7, 1e-8),
}


def tolerance(dtype: torch.dtype) -> tuple[float, float]:
    """``(rtol, atol)`` for comparing results computed in ``dtype`` with a reference."""
    if dtype not in _TOLERANCES:
        raise ValueError(f"no tolerance for dtype {dtype}; expected one of {sorted(map(str, _TOLERANCES))}")
    return _TOLERANCES[dtype]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("fuseseg", "device / dtype matrix")
    group.addoption(
        "--device",
        action="append",
        default=None,
        help=f"devices for tests taking `device`: comma-separated names of {DEVICES} or 'all' (default: cpu)",
    )
    group.addoption(
        "--dtype",
        action="append",
        default=None,
        help=f"dtypes for tests taking `dtype`: comma-separated names of {tuple(DTYPES)} or 'all' "
        f"(default: {DEFAULT_DTYPES})",
    )


def _selected(values: list[str] | None, default: str, known: tuple[str, ...], option: str) -> list[str]:
    names: list[str] = []
    for value in values or [default]:
        for name in filter(None, (part.strip() for part in value.split(","))):
            if name == "all":
                names.extend(known)
            elif name in known:
                names.append(name)
            else:
                raise pytest.UsageError(f"{option}: unknown value {name!r}; expected 'all' or names of {known}")
    return list(dict.fromkeys(names))  # unique, in the order given


def selected_devices(config: pytest.Config) -> list[str]:
    """The device names ``--device`` selects, in order."""
    return _selected(config.getoption("--device"), DEFAULT_DEVICES, DEVICES, "--device")


def selected_dtypes(config: pytest.Config) -> list[str]:
    """The dtype names ``--dtype`` selects, in order."""
    return _selected(config.getoption("--dtype"), DEFAULT_DTYPES, tuple(DTYPES), "--dtype")


def pytest_configure(config: pytest.Config) -> None:
    # Bad option values fail at start-up, not in the middle of a collection.
    selected_devices(config)
    selected_dtypes(config)


def _device_param(name: str) -> object:
    if name == "cuda":
        return pytest.param(
            name,
            marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")],
        )
    return name


def _parametrized_elsewhere(metafunc: pytest.Metafunc, argname: str) -> bool:
    """Whether the test's own parametrize mark or the fixture that serves it (own ``params``) sets ``argname``."""
    # pytest's own fixture parametrisation reads the same private table; without it, assume ours serves the test.
    fixturedefs = getattr(metafunc, "_arg2fixturedefs", {}).get(argname, ())
    if fixturedefs and fixturedefs[-1].params is not None:
        return True
    for mark in metafunc.definition.iter_markers(name="parametrize"):
        names = mark.args[0] if mark.args else mark.kwargs.get("argnames", ())
        if isinstance(names, str):
            names = [n.strip() for n in names.split(",")]
        if argname in names:
            return True
    return False


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "device" in metafunc.fixturenames and not _parametrized_elsewhere(metafunc, "device"):
        devices = selected_devices(metafunc.config)
        metafunc.parametrize("device", [_device_param(d) for d in devices], indirect=True, scope="function")
    if "dtype" in metafunc.fixturenames and not _parametrized_elsewhere(metafunc, "dtype"):
        metafunc.parametrize("dtype", selected_dtypes(metafunc.config), indirect=True, scope="function")


@pytest.fixture
def device(request: pytest.FixtureRequest) -> torch.device:
    """The device under test (one of ``--device``)."""
    # Without a parameter (requested through request.getfixturevalue), the first selected device.
    return torch.device(getattr(request, "param", selected_devices(request.config)[0]))


@pytest.fixture
def dtype(request: pytest.FixtureRequest) -> torch.dtype:
    """The floating dtype under test (one of ``--dtype``)."""
    return DTYPES[getattr(request, "param", selected_dtypes(request.config)[0])]


@pytest.fixture(name="tolerance")
def tolerance_fixture() -> object:
    """The function ``tolerance(dtype) -> (rtol, atol)``."""
    return tolerance
