import os

import pytest
import torch

from torchadp import aot

# the plain path for every process the tests start too (an experiment run as a command)
os.environ["TORCHADP_CACHE_DIR"] = ""


@pytest.fixture(autouse=True)
def _no_packages():
    """The plain path: compiled chunks traced by ``torch.compile``, no package (``torchadp.aot``).

    So the suite shows that torchadp works without its packages, the part of
    :mod:`torchadp.compile` that leans most on torch's internals; and a
    package costs about 15 s a graph to build, where inductor's disk cache
    serves a trace in a few seconds. The tests of packages ask for
    ``package_cache`` and are marked ``packages`` (``pytest -m "not packages"``
    leaves them out).
    """
    aot.set_cache_dir(None)
    yield
    aot.set_cache_dir(None)


@pytest.fixture
def package_cache(tmp_path):
    """A fresh package directory for this test."""
    aot.set_cache_dir(tmp_path / "packages")
    return tmp_path / "packages"


@pytest.fixture(autouse=True)
def _float64_default():
    """Tests compare against exact truths: float64 unless a test says otherwise."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture
def refused(tmp_path, capsys):
    """``refused(main, argv, flag)``: an experiment's ``main`` exits 2, names ``flag``, writes nothing."""
    def check(main, argv, flag):
        out = tmp_path / "refused"
        with pytest.raises(SystemExit) as info:
            main(argv + ["--out", str(out)])
        assert info.value.code == 2 and flag in capsys.readouterr().err
        assert not out.exists()
    return check


def pytest_configure(config):
    config.addinivalue_line("markers", "packages: a test of torchadp's compiled packages "
                                       "(it asks for the package_cache fixture)")
    config.addinivalue_line("markers", "compiled: a test of a compiled path, skipped on a torch "
                                       "older than those it is tested on (torchadp.compile)")
    config.addinivalue_line("markers", "forks_a_build: a test whose package is built in a fork "
                                       "of the worker; run first on the Ray cluster's worker")


def pytest_collection_modifyitems(items):
    """Marks the tests of packages; the tests of an ``xdist_group`` first (the Ray cluster's:
    about 110 s on one worker, one after another): collected last, they were the suite's tail
    while the other worker idled.

    ``forks_a_build`` tests join that group and run first in it: a fork of a worker in which
    Ray has run segfaults in Ray's ``_raylet.so`` (logged in ``dmesg``), and the detached
    build is lost without a record. Ray runs in the group's tests, and in some others of
    ``test_sweep.py`` wherever xdist puts them, so first on the group's worker is the one
    place sure to come before it."""
    from torchadp import compile as compiling

    old = pytest.mark.skip(reason=f"torch {torch.__version__} is older than the compiled paths'")
    for item in items:
        if "package_cache" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.packages)
        if item.get_closest_marker("compiled") and not compiling.supported():
            item.add_marker(old)
        if item.get_closest_marker("forks_a_build"):
            item.add_marker(pytest.mark.xdist_group("ray_cluster"))
    items.sort(key=lambda item: (item.get_closest_marker("xdist_group") is None,
                                 item.get_closest_marker("forks_a_build") is None))
