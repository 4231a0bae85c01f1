import os

import matplotlib
import pytest

matplotlib.use("Agg")
os.environ.setdefault("VIBCTL_CACHE", os.path.join(os.path.dirname(__file__), "..", ".vibctl_cache"))


@pytest.fixture(scope="session")
def f3_model():
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    return build_model(load_preset("csp-f3"))


@pytest.fixture(scope="session")
def mill_model():
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    return build_model(load_preset("csp-f2-f4"))
