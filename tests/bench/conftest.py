import pytest


@pytest.fixture
def bench_env(tmp_path, monkeypatch):
    """Run in a fresh folder with a private pool cache."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CKIL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CKIL_NO_PROGRESS", "1")
    return tmp_path
