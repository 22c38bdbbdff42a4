"""Command line: ``python -m aoc.run target=<stage> group=<name> preset=<name> [key=value ...]``.

Composes the Hydra config from ``conf/`` and hands it to the DAG runner. Works with Hydra
multirun (``-m split.threshold=0.3,0.5``): every job computes its own cache keys, so jobs share
upstream artifacts and never write the same folder.
"""

from omegaconf import DictConfig, OmegaConf

from aoc.app import PIPELINE, ROOT, cli  # noqa: F401  (ROOT: importing app registers ${aoc_root:})


@cli
def main(cfg: DictConfig) -> None:
    from aoc_core.runner.pipeline import run_pipeline

    run_pipeline(
        cfg,
        PIPELINE,
        target=cfg.target,
        dry_run=cfg.dry_run,
        force=cfg.force,
        workers=cfg.workers,
        progress=cfg.progress,
        gl_platform=cfg.gl_platform,
        trainer=OmegaConf.to_container(cfg.trainer, resolve=True),
        shard=None if cfg.shard.index is None else (int(cfg.shard.index), int(cfg.shard.count)),
    )


if __name__ == "__main__":
    main()
