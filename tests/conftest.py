from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_data(name: str) -> Path:
    """A third-party data set from ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"third-party data {path} is absent (it lives beside the checkout, not in it)")
    return path


@pytest.fixture(scope="session")
def lego():
    return shared_data("lego-25")


@pytest.fixture(scope="session")
def fox():
    return shared_data("fox")
