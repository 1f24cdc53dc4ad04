"""The deploy bundle (issue 27): ONNX models of a hierarchy plus ``bundle.json``.

- `hmt_core.export.runtime`: reads and checks a bundle and steps it live with numpy and onnxruntime
  only (`BundlePilot`, the mirror of `Dispatcher.step`). It imports no torch and nothing of
  `hmt_core.models`, so the car can run it without the training stack (an import-linter contract).
- `hmt_core.export.onnx`: writes a bundle from a folder of checkpoints (torch, the legacy TorchScript
  ONNX exporter) and checks the ONNX path against the torch path before anything is kept.

This ``__init__`` imports neither, so importing the runtime never pulls torch.
"""
