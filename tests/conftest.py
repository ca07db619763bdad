import pytest
import torch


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
