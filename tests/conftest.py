import os

import torch

# Under pytest-xdist each worker gets one thread: two workers on two cores, no oversubscription.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)


def randomize_head(model, std: float = 0.05, seed: int = 0):
    """The builder zero-initializes a model's output layer; tests that compare outputs or check that
    gradients reach every layer give it random weights first."""
    g = torch.Generator().manual_seed(seed)
    head = [m for m in model.mods[model.output].modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        head.weight.copy_(torch.randn(head.weight.shape, generator=g) * std)
    return model
