import os
from pathlib import Path

import pytest
import torch

try:
    from playwright.sync_api import sync_playwright
except ModuleNotFoundError:
    sync_playwright = None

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


# --- the browser tests (tests/test_view.py, tests/test_monitor.py) ------------------------------------
CHROMIUM = "/usr/bin/chromium"
SHOTS = os.environ.get("HMT_SCREENSHOTS")  # make screenshots: the pages are saved as PNGs there
NEEDS = None if sync_playwright is not None and os.path.exists(CHROMIUM) else (
    "the browser tests need playwright (pip install playwright) and Debian's chromium (apt-get install chromium)")


def shot(page, name: str) -> None:
    """Save the page as docs' screenshot `name` when HMT_SCREENSHOTS names a folder."""
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / name), full_page=True)


@pytest.fixture(scope="module")
def browser():
    """Debian's chromium through Playwright (skipped, with one line, where either is missing)."""
    if NEEDS:
        pytest.skip(NEEDS)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()
