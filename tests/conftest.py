import pytest
import torch

from torchadp import aot


@pytest.fixture(autouse=True)
def _no_packages():
    """Compiled chunks are traced by ``torch.compile`` here, not packaged (:mod:`torchadp.aot`).

    A package costs about 15 s a graph to build; inductor's disk cache serves
    a trace in a few seconds. The tests of packages ask for ``package_cache``.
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


def pytest_collection_modifyitems(items):
    """The tests of an ``xdist_group`` first (the Ray cluster's: about 110 s on one worker, one
    after another): collected last, they were the suite's tail while the other worker idled."""
    items.sort(key=lambda item: item.get_closest_marker("xdist_group") is None)
