"""Command line: ``python -m stages.run target=<stage> group=<name> preset=<name> [key=value ...]``.

Composes the Hydra config from ``conf/`` and hands it to the DAG runner. Works with Hydra
multirun (``-m split.threshold=0.3,0.5``): every job computes its own cache keys, so jobs share
upstream artifacts and never write the same folder.
"""

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

ROOT = Path(__file__).resolve().parents[1]
OmegaConf.register_new_resolver("aoc_root", lambda: str(ROOT), replace=True)


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from aoc_core.meshes import MeshError
    from aoc_core.pipeline import StageFailed, run_pipeline

    try:
        run_pipeline(cfg, ROOT / "pipeline.yaml", target=cfg.target, dry_run=cfg.dry_run, force=cfg.force,
                     workers=cfg.workers, progress=cfg.progress, gl_platform=cfg.gl_platform,
                     trainer=OmegaConf.to_container(cfg.trainer, resolve=True),
                     shard=None if cfg.shard.index is None else (int(cfg.shard.index), int(cfg.shard.count)))
    except (StageFailed, MeshError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
