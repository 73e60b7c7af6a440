"""LightningDataModule streaming WebDataset mesh shards with bucketing and a curriculum.

Trainer settings it relies on (conf/trainer/default.yaml has them):

- ``reload_dataloaders_every_n_epochs=1``: ``train_dataloader`` is requested each epoch and
  picks the curriculum stage from ``trainer.global_step``; an "epoch" is
  ``min(epoch_steps, steps left in the stage)`` optimizer steps, so it never crosses a
  stage boundary, and a resumed run lands in the stage its global step belongs to.
  Within a stage the same DataLoader (persistent workers) and the same endless stream are
  returned every epoch: the stream continues where the last epoch stopped instead of
  restarting at the top of a shard. A new stage (or a new rank layout) builds a new one.
  With ``trainer.overfit_batches`` the stream is fixed: every epoch the same batches.
- ``use_distributed_sampler=False``: the streams split shards over ranks themselves.
- ``max_epochs=-1`` with ``max_steps`` = the curriculum's total steps (sum of ``steps``).
- validation metrics logged with ``on_epoch=True`` (ranks may get different numbers of
  validation batches: each sample is read exactly once, and shards differ in size).

Add ``amm_lightning.data.curriculum.CurriculumCallback`` to log ``curriculum/stage`` and
to warn about settings that would stop the stages from switching. Each batch carries
``batch["skipped"]``: bad samples/shards the producing worker skipped since its previous
batch; sum it into a metric. With ``plan_topology`` each batch also carries
``batch["topology_plan"]`` (models.topology.TopologyPlan, the network's ``plan=``). A
training stream with no usable sample in its shards raises pipeline.StreamError (counts
per filter/rejection reason) on every rank instead of waiting forever.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import lightning.pytorch as pl
from torch.utils.data import DataLoader

from amm_lightning.data.curriculum import Stage, StagePosition, parse_stages, stage_at, total_steps
from amm_lightning.data.pipeline import NORMALISE_MODES, MeshStream, StreamSpec
from amm_lightning.data.sources import DataFolderError, manifest_sample_counts, resolve_shards, what_to_run

# sqrt(2)-spaced edges: on the demo data a batch pads 6-10% of its vertex slots, where
# octave edges (512/1024/...) padded 23-30% (bench/loader_bench.py)
DEFAULT_VERTEX_BUCKETS = (64, 128, 256, 512, 768, 1024, 1536, 2048, 3072, 4096, 6144, 8192)


def _plain(x: Any) -> Any:
    try:
        from omegaconf import OmegaConf
    except ImportError:  # pragma: no cover
        return x
    return OmegaConf.to_container(x, resolve=True) if OmegaConf.is_config(x) else x


class ContinuingLoader(DataLoader):
    """DataLoader for the persistent training stream. Lightning asks for ``iter()`` twice at
    the start of every epoch after the first (FitLoop.setup_data, then
    TrainingEpochLoop.on_run_start); with persistent workers the second call would reset
    the workers and throw away the batches they had already prefetched from the endless
    stream. A repeated request before any batch was taken returns the running iterator."""

    def __iter__(self):
        it = getattr(self, "_iterator", None)
        if self.persistent_workers and self.num_workers > 0 and it is not None and getattr(it, "_num_yielded", None) == 0:
            return it
        return super().__iter__()


class MeshDataModule(pl.LightningDataModule):
    """Args:
        data_dir: root of the subset folders; subset names in shard specs resolve under it
            (``DM_4096v_16f_train`` -> ``{data_dir}/DM_4096v_16f_train/manifest.json``).
        stages: list of {name, train, frames, steps, val, test, batch_size, max_tokens};
            ``train``/``val``/``test`` are shard specs: subset names, paths, globs, brace
            patterns, ``pipe:`` commands, http(s) or fsspec URLs (s3://...), or lists.
        vertex_buckets: vertex-count bucket edges; a batch never mixes buckets.
        batch_size / max_tokens: defaults for stages that set neither. ``max_tokens``
            bounds padded vertex slots x chunks x batch size; with both, both apply.
        steps_per_stage: default ``steps`` for stages without one (null: open-ended,
            allowed for the last stage only).
        epoch_steps: optimizer steps per training epoch (how often the stage is checked).
        shuffle_buffer: decoded samples held per worker for shuffling. Memory per worker
            is about shuffle_buffer x (12 T N bytes of vertices + 12 N of normals), plus the
            faces, edges and incidence of the distinct meshes in it (~200 N bytes each): ~0.8 MB per
            4096-vertex 16-frame sample, ~6.4 MB per 8192-vertex 64-frame one.
        val / test: shard specs used for every stage (else each stage's own; test falls
            back to the last stage's).
        val_batch_size / val_max_tokens: evaluation batching (default: the stage's).
        max_vertices: drop larger meshes (silently; they are not errors).
        min_frames: drop shorter sequences. Sequences longer than the stage's ``frames``
            are cropped at a random start (evaluation: start 0); shorter ones keep their
            length, get ceil(T/16) chunks and a frame_mask over the padded tail.
        compute_normals: put frame-0 vertex normals in the batch (else no "normals" key).
        topology_cache: per-worker LRU size of per-mesh edge lists (windows of one clip
            share faces); 0 disables.
        plan_topology: build each batch's PLTA topology plan in the loader workers and put
            it in the batch as ``topology_plan`` (the network's ``plan=``), so a training or
            validation step never waits on a new mesh's hop bands and sparse layout.
            "auto": with the options of the first network in the trainer's LightningModule
            that has ``plan_options()`` (DyMeshVAEFlex; none found: off); a dict: the
            keyword arguments of ``models.topology.plan_topology`` (l_hop, mode, ...);
            null: off (the network plans, with its own per-process cache).
        normalise: "prep" (default: the coordinates data_prep wrote, each clip scaled by
            the extent of all its frames) or "rest" (each cropped clip re-scaled by its first
            frame, as a sampler normalises the static mesh it is given; the generator's
            default: otherwise the rest pose's size tells SGTT how far the clip moves).
        clip_start_only: keep only windows that begin at frame 0 of their source clip
            (cropped at frame 0): motions that start from the rest pose, as a sampler
            animates a static mesh. Generator data: a window from mid-clip starts at any
            phase of its motion, and a tiny flow averages those modes into a torn blur.
        motion_augment: probability that a training clip gets a random rigid motion (turn
            about a random axis, drift, hops) composed on (data.augment; 0 = off, the paper).
        heading_augment: probability that a training clip is turned, every frame alike, to
            a random heading about +y (data.augment.random_heading; 0 = off): VAE data from
            clips written in their shape's own frame (data_prep --synthetic-orientation fixed).
        seed: base seed; training streams are seeded by (seed, stage, the global step and
            epoch at which they were built, rank, worker).
        rank / world_size: override the trainer's (tests, tools).
    """

    def __init__(
        self,
        stages: Sequence[dict],
        data_dir: str | None = None,
        vertex_buckets: Sequence[int] = DEFAULT_VERTEX_BUCKETS,
        batch_size: int | None = None,
        max_tokens: int | None = None,
        steps_per_stage: int | None = None,
        epoch_steps: int = 1000,
        num_workers: int = 2,
        val_num_workers: int | None = None,
        shuffle_buffer: int = 256,
        val: Any = None,
        test: Any = None,
        val_batch_size: int | None = None,
        val_max_tokens: int | None = None,
        max_vertices: int | None = None,
        min_frames: int = 2,
        compute_normals: bool = True,
        topology_cache: int = 64,
        pin_memory: bool = False,
        prefetch_factor: int | None = 2,
        plan_topology: str | dict | None = None,
        normalise: str = "prep",
        motion_augment: float = 0.0,
        heading_augment: float = 0.0,
        clip_start_only: bool = False,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
    ):
        super().__init__()
        if normalise not in NORMALISE_MODES:
            raise ValueError(f"data.normalise must be one of {NORMALISE_MODES}, got {normalise!r}")
        self.normalise = normalise
        for name, p in (("motion_augment", motion_augment), ("heading_augment", heading_augment)):
            if not 0.0 <= float(p) <= 1.0:
                raise ValueError(f"data.{name} is a probability in [0, 1], got {p!r}")
        self.motion_augment, self.heading_augment = float(motion_augment), float(heading_augment)
        self.clip_start_only = bool(clip_start_only)
        self.data_dir = None if data_dir is None else str(data_dir)
        self.stages: list[Stage] = parse_stages(_plain(stages), batch_size, max_tokens,
                                                  steps_per_stage)
        self.vertex_buckets = sorted(int(e) for e in _plain(vertex_buckets))
        if epoch_steps < 1:
            raise ValueError(f"epoch_steps must be >= 1, got {epoch_steps}")
        self.epoch_steps = int(epoch_steps)
        self.num_workers = int(num_workers)
        self.val_num_workers = self.num_workers if val_num_workers is None else int(val_num_workers)
        self.shuffle_buffer = int(shuffle_buffer)
        self.val_spec = _plain(val)
        self.test_spec = _plain(test)
        self.val_batch_size = val_batch_size
        self.val_max_tokens = val_max_tokens
        self.max_vertices = max_vertices
        self.min_frames = int(min_frames)
        self.compute_normals = bool(compute_normals)
        self.topology_cache = int(topology_cache)
        self.pin_memory = bool(pin_memory)
        self.prefetch_factor = prefetch_factor
        plan_topology = _plain(plan_topology)
        if not (plan_topology is None or plan_topology == "auto" or isinstance(plan_topology, dict)):
            raise ValueError(f"data.plan_topology must be 'auto', null or a dict of plan_topology "
                             f"options, got {plan_topology!r}")
        self.plan_topology = plan_topology
        self.seed = int(seed)
        self._rank = rank
        self._world_size = world_size
        self._urls: dict[str, list[str]] = {}
        self._counts: dict[str, dict[str, int]] = {}
        self.train_stage_index: int | None = None  # stage of the stream last built
        self._train_loader: DataLoader | None = None
        self._train_loader_key: tuple | None = None

    # ---- resolution ---------------------------------------------------------------
    def _resolve(self, spec: Any) -> list[str]:
        key = repr(spec)
        if key not in self._urls:
            try:
                self._urls[key] = resolve_shards(spec, self.data_dir)
            except DataFolderError as e:  # say what makes the missing subsets
                raise DataFolderError(f"{e}; {what_to_run(spec, self.data_dir, e.empty)}") from None
            self._counts[key] = manifest_sample_counts(self._urls[key])
        return self._urls[key]

    def _expected(self, spec: Any) -> dict[str, int]:
        self._resolve(spec)
        return self._counts[repr(spec)]

    def _eval_spec(self, split: str, stage: Stage) -> Any:
        if split == "val":
            return self.val_spec if self.val_spec is not None else stage.val
        if self.test_spec is not None:
            return self.test_spec
        return stage.test if stage.test is not None else self.stages[-1].test

    def setup(self, stage: str | None = None) -> None:
        # resolve every spec the run will need now, so a missing pattern fails at setup
        for st in self.stages:
            if stage in (None, "fit"):
                self._resolve(st.train)
            if stage in (None, "fit", "validate") and self._eval_spec("val", st) is not None:
                self._resolve(self._eval_spec("val", st))
            if stage in (None, "test") and self._eval_spec("test", st) is not None:
                self._resolve(self._eval_spec("test", st))

    # ---- ranks and steps ----------------------------------------------------------
    def _rank_world(self) -> tuple[int, int]:
        if self._rank is not None:
            return int(self._rank), int(self._world_size or 1)
        trainer = self._trainer_or_none()
        if trainer is not None:
            return int(trainer.global_rank), int(trainer.world_size)
        if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
            return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
        return 0, 1

    def _trainer_or_none(self):
        try:
            return self.trainer
        except RuntimeError:
            return None

    def _progress(self) -> tuple[int, int, int]:
        """(global_step, epoch, accumulate_grad_batches) of the attached trainer."""
        trainer = self._trainer_or_none()
        if trainer is None:
            return 0, 0, 1
        return int(trainer.global_step), int(trainer.current_epoch), int(trainer.accumulate_grad_batches)

    def _overfit(self) -> bool:
        """trainer.overfit_batches > 0 (debug=overfit): the training batches must repeat."""
        trainer = self._trainer_or_none()
        return bool(trainer is not None and (getattr(trainer, "overfit_batches", 0) or 0) > 0)

    def topology_plan_options(self) -> dict | None:
        """plan_topology keyword arguments for the loader workers (see ``plan_topology``)."""
        if self.plan_topology is None or isinstance(self.plan_topology, dict):
            return self.plan_topology
        trainer = self._trainer_or_none()
        module = getattr(trainer, "lightning_module", None) if trainer is not None else None
        if module is None:
            return None
        for m in module.modules():
            if callable(getattr(m, "plan_options", None)):
                return dict(m.plan_options())
        return None

    def stage_position(self, global_step: int | None = None) -> StagePosition:
        return stage_at(self.stages, self._progress()[0] if global_step is None else global_step)

    @property
    def total_steps(self) -> int | None:
        return total_steps(self.stages)

    # ---- streams ------------------------------------------------------------------
    def _epoch_batches(self, global_step: int, accumulate: int) -> int:
        pos = stage_at(self.stages, global_step)
        left = pos.steps_left(global_step)
        steps = self.epoch_steps if not left else min(self.epoch_steps, left)
        return steps * accumulate

    def train_stream(self, global_step: int, epoch: int = 0, accumulate: int = 1,
                     rank: int | None = None, world_size: int | None = None) -> MeshStream:
        """The endless training stream of the stage that owns ``global_step``; its length
        (one epoch) is ``min(epoch_steps, steps left in the stage) x accumulate`` batches.
        Under ``trainer.overfit_batches`` it is fixed (seeded independently of step and
        epoch, the same batches every epoch)."""
        pos = stage_at(self.stages, global_step)
        fixed = self._overfit()
        r, w = self._rank_world() if rank is None else (rank, world_size or 1)
        st = pos.stage
        return MeshStream(StreamSpec(
            urls=self._resolve(st.train), frames=st.frames, vertex_buckets=self.vertex_buckets,
            batch_size=st.batch_size, max_tokens=st.max_tokens, train=True,
            num_batches=self._epoch_batches(global_step, accumulate), shuffle_buffer=self.shuffle_buffer,
            seed=self.seed, stage_index=pos.index, epoch=0 if fixed else epoch,
            start_step=0 if fixed else global_step, fixed=fixed, stage_name=st.name,
            rank=r, world_size=w, min_frames=self.min_frames, max_vertices=self.max_vertices,
            compute_normals=self.compute_normals, topology_cache=self.topology_cache,
            expected_samples=self._expected(st.train), topology_plan=self.topology_plan_options(),
            normalise=self.normalise, motion_augment=self.motion_augment, heading_augment=self.heading_augment,
            clip_start_only=self.clip_start_only,
        ))

    def eval_stream(self, split: str, stage_index: int | None = None, rank: int | None = None,
                    world_size: int | None = None) -> MeshStream | None:
        if split not in ("val", "test"):
            raise ValueError(f"split must be val or test, got {split!r}")
        if stage_index is None:
            stage_index = self.stage_position().index if split == "val" else len(self.stages) - 1
        st = self.stages[stage_index]
        spec = self._eval_spec(split, st)
        if spec is None:
            return None
        r, w = self._rank_world() if rank is None else (rank, world_size or 1)
        return MeshStream(StreamSpec(
            urls=self._resolve(spec), frames=st.frames, vertex_buckets=self.vertex_buckets,
            batch_size=self.val_batch_size if self.val_batch_size is not None else st.batch_size,
            max_tokens=self.val_max_tokens if self.val_max_tokens is not None else st.max_tokens,
            train=False, seed=self.seed, stage_index=stage_index, rank=r, world_size=w,
            min_frames=self.min_frames, max_vertices=self.max_vertices,
            compute_normals=self.compute_normals, topology_cache=self.topology_cache,
            stage_name=st.name, expected_samples=self._expected(spec),
            topology_plan=self.topology_plan_options(), normalise=self.normalise,
            clip_start_only=self.clip_start_only,
        ))

    def loader(self, stream: MeshStream, num_workers: int, persistent: bool = False) -> DataLoader:
        # batching happens inside the stream (bucketing), hence batch_size=None. A plain
        # DataLoader (not wds.WebLoader, which wraps one in a pipeline) keeps len() and
        # Lightning's DataLoader handling intact. persistent: workers (and with them the
        # endless training stream inside each) live from one epoch to the next.
        cls = ContinuingLoader if persistent else DataLoader
        return cls(
            stream, batch_size=None, num_workers=num_workers, pin_memory=self.pin_memory,
            persistent_workers=persistent and num_workers > 0,
            prefetch_factor=self.prefetch_factor if num_workers > 0 else None,
        )

    def train_dataloader(self) -> DataLoader:
        step, epoch, accumulate = self._progress()
        pos = stage_at(self.stages, step)
        key = (pos.index, *self._rank_world(), accumulate, self._overfit())
        if self._train_loader is not None and key == self._train_loader_key:
            # same stage: the same loader and stream, only this epoch's length is new (the
            # main-process copy's length is what Lightning reads; a shorter last epoch of a
            # stage is cut there, and the next request builds the next stage's stream)
            self._train_loader.dataset.spec.num_batches = self._epoch_batches(step, accumulate)
            return self._train_loader
        self._close_train_loader()
        stream = self.train_stream(step, epoch, accumulate)
        self.train_stage_index = stream.spec.stage_index
        self._train_loader = self.loader(stream, self.num_workers, persistent=True)
        self._train_loader_key = key
        return self._train_loader

    def _close_train_loader(self) -> None:
        loader, self._train_loader, self._train_loader_key = self._train_loader, None, None
        iterator = getattr(loader, "_iterator", None)
        if iterator is not None and hasattr(iterator, "_shutdown_workers"):
            iterator._shutdown_workers()  # the previous stage's persistent workers
        if loader is not None:
            loader._iterator = None

    def teardown(self, stage: str | None = None) -> None:
        if stage in (None, "fit"):
            self._close_train_loader()

    def val_dataloader(self):
        stream = self.eval_stream("val")
        return [] if stream is None else self.loader(stream, self.val_num_workers)

    def test_dataloader(self):
        stream = self.eval_stream("test")
        return [] if stream is None else self.loader(stream, self.val_num_workers)
