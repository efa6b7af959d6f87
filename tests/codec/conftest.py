import pytest

from codec.baselines.synthetic import synthetic_frame
from codec.zoo import initial_model


@pytest.fixture(scope="session")
def sparc_model():
    return initial_model("sparc")


@pytest.fixture(scope="session")
def hyperprior_model():
    return initial_model("hyperprior")


@pytest.fixture
def image():
    return synthetic_frame(128, 128)


@pytest.fixture(scope="session")
def costly_model():
    """The initial model with hyper-decoder scales around e^1: every y entry costs bits,
    as in a trained model (the untrained one predicts scales near zero)."""
    import torch

    from codec.zoo import _finish

    lm = initial_model("sparc")
    m = lm.model.cfg.M
    with torch.no_grad():
        lm.model.backbone.h_s_head.bias[m:] += 3.0
    return _finish(lm.model, {**lm.manifest, "model_id": "sparc-costly-test"})
