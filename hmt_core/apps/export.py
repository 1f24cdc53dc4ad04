"""`hmt export checkpoints=<folder> out=<bundle>`: the deploy bundle of a hierarchy (or of PilotNet
alone): one ONNX model per network as the live step runs it, ``bundle.json`` and the export report
with its parity figures (hmt_core.export.writer, docs/deploy.md)."""
from __future__ import annotations

from omegaconf import OmegaConf

from hmt_core.config import hydra_app
from hmt_core.export.writer import export_bundle, report_table

from ._common import output_folder


@hydra_app("export")
def main(cfg) -> None:
    out = output_folder("out", cfg.out)
    cal = cfg.get("deploy", {}).get("calibration")
    report = export_bundle(str(cfg.checkpoints), out, classifier=str(cfg.classifier), servants=cfg.get("servants"),
                           throttle=float(cfg.pilot_throttle), handover=cfg.get("handover"),
                           task_filter=cfg.get("task_filter"),
                           calibration=OmegaConf.to_container(cal, resolve=True) if cal is not None else None,
                           parity_n=int(cfg.parity_frames), parity_sim=int(cfg.parity_sim),
                           parity_track=str(cfg.parity_track), seed=int(cfg.seed), overwrite=bool(cfg.overwrite))
    print(report_table(report))
    print(f"bundle: {out}")


if __name__ == "__main__":
    main()
