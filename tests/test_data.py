"""The trainer's data path: per-rank sampler, by-log validation split, batch reads, spawn workers, and the
refusal of a cache built for another config."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from _trainer_cache import ensure_trainer_cache
from cache.reader import CacheReader
from latentwam.config import load_experiment
from latentwam.data import (CacheDataset, CacheMismatchError, DataConfig, EpochSampler, build_loader,
                            check_cache_compatible, split_by_log)
from wamcore.config import ConfigError


@pytest.fixture(scope="module")
def cache(demo_dataset, tmp_path_factory):
    return ensure_trainer_cache(demo_dataset, tmp_path_factory.getbasetemp())


def test_ranks_get_disjoint_shares_reshuffled_per_epoch():
    samplers = [EpochSampler(23, rank=r, world_size=3, seed=5) for r in range(3)]
    shares = [list(s) for s in samplers]
    assert all(len(s) == 23 // 3 for s in shares)
    flat = sum(shares, [])
    assert len(set(flat)) == len(flat)  # disjoint
    for s in samplers:
        s.set_state(1, 0)
    again = [list(s) for s in samplers]
    assert again != shares and len(set(sum(again, []))) == 21  # a new permutation, still disjoint
    fresh = EpochSampler(23, rank=1, world_size=3, seed=5)
    assert list(fresh) == shares[1]  # deterministic in (seed, epoch)


def test_sampler_resumes_mid_epoch_with_the_remaining_indices():
    full = EpochSampler(40, rank=0, world_size=2, seed=1, epoch_length=16)
    full.set_state(3, 0)
    order = list(full)
    assert len(order) == 16
    resumed = EpochSampler(40, rank=0, world_size=2, seed=1, epoch_length=16)
    resumed.set_state(3, 6)
    assert list(resumed) == order[6:] and len(resumed) == 10
    with pytest.raises(ValueError, match="position 17"):
        resumed.set_state(3, 17)


def test_validation_is_carved_out_by_log():
    logs = ["a"] * 3 + ["b"] * 4 + ["c"] * 5 + ["d"] * 2
    train, val = split_by_log(logs, DataConfig(val_logs=("c",)))
    assert set(val) == {7, 8, 9, 10, 11} and set(train) | set(val) == set(range(14)) and not set(train) & set(val)
    t1, v1 = split_by_log(logs, DataConfig(val_fraction=0.5))
    t2, v2 = split_by_log(list(reversed(logs))[::-1], DataConfig(val_fraction=0.5))
    assert np.array_equal(v1, v2) and len({logs[i] for i in v1}) == 2  # deterministic, whole logs
    assert not {logs[i] for i in v1} & {logs[i] for i in t1}
    with pytest.raises(ConfigError, match="data.val_logs"):
        split_by_log(logs, DataConfig(val_logs=("zzz",)))


def test_batch_read_equals_per_sample_reads_with_few_storage_calls(cache):
    path, _, _ = cache
    ds = CacheDataset(str(path), [0, 1, 2, 3])
    batch = ds.__getitems__([0, 1, 2, 3])
    reads = ds.reader.storage_reads
    assert reads <= 2 * 2  # images + features, one slice per contiguous run of frames (a sample spans 12 frames)
    for i in range(4):
        single = ds[i]
        for k, v in single.items():
            np.testing.assert_array_equal(batch[k][i], v, err_msg=k)
    assert batch["images"].shape[:3] == (4, 4, 3) and batch["features"].shape[-1] == 64


def test_spawn_worker_loader_matches_main_process(cache):
    path, _, _ = cache
    cfg = DataConfig(num_workers=1, start_method="spawn", prefetch_factor=2, persistent_workers=True)
    ds = CacheDataset(str(path), np.arange(8))
    sampler = EpochSampler(len(ds), seed=3, epoch_length=8)
    loader = build_loader(ds, sampler, batch_size=4, cfg=cfg, device=torch.device("cpu"))
    got = list(loader)
    direct = ds.__getitems__(list(range(len(ds))))  # read in this process
    order = sampler.epoch_indices(0)
    for j, b in enumerate(got):
        assert isinstance(b["images"], torch.Tensor) and b["images"].dtype == torch.uint8
        rows = order[4 * j : 4 * j + 4]
        np.testing.assert_array_equal(b["sample_index"].numpy(), rows)
        np.testing.assert_array_equal(b["features"].numpy(), direct["features"][rows])


@pytest.mark.parametrize("workers,prefetch", [(1, 1), (2, 2)])
def test_shared_slot_loader_gives_the_plain_loaders_batches_for_every_epoch(cache, workers, prefetch):
    """Workers read into shared slots and send slot numbers; the batches are those of the DataLoader's own
    transfer (values, order, the short last batch), epoch after epoch with persistent workers."""
    from latentwam.data import SlotLoader

    path, _, _ = cache
    ds_n = 10  # batches of 4: the last one of each epoch has 2 samples (drop_last=False)
    plain_cfg = DataConfig(num_workers=1, start_method="forkserver", shared_batches=False)
    cfg = DataConfig(num_workers=workers, start_method="forkserver", prefetch_factor=prefetch, shared_batches=True)
    loaders = {}
    for name, c in (("plain", plain_cfg), ("slots", cfg)):
        sampler = EpochSampler(ds_n, seed=4, epoch_length=ds_n)
        loaders[name] = (build_loader(CacheDataset(str(path), np.arange(ds_n)), sampler, batch_size=4, cfg=c,
                                      device=torch.device("cpu"), drop_last=False), sampler)
    assert isinstance(loaders["slots"][0], SlotLoader) and not isinstance(loaders["plain"][0], SlotLoader)
    assert loaders["slots"][0].slots.slots_per_worker == prefetch + (2 if workers == 1 else 1)  # slots_needed
    for epoch in range(3):
        got = {}
        for name, (loader, sampler) in loaders.items():
            sampler.set_state(epoch, 0)
            got[name] = [{k: v.clone() for k, v in b.items()} for b in loader]  # copies: slots are reused
        assert [len(b["sample_index"]) for b in got["slots"]] == [4, 4, 2]
        for a, b in zip(got["plain"], got["slots"]):
            assert set(a) == set(b)
            for k in a:
                assert torch.equal(a[k], b[k]), (epoch, k)


def test_slots_that_do_not_fit_in_shared_memory_are_refused_naming_the_setting(tmp_path):
    from latentwam.data import SharedBatchSlots

    shapes = {"features": ((4, 3, 512, 2048), np.dtype(np.float16))}  # 25 MB per sample
    st = os.statvfs("/dev/shm")
    free_samples = st.f_bavail * st.f_frsize // (4 * 3 * 512 * 2048 * 2)
    with pytest.raises(ConfigError, match=r"data.shared_batches.*GiB of shared memory.*--shm-size"):
        SharedBatchSlots(shapes, batch_size=int(free_samples) + 1, num_workers=1, slots_per_worker=1)
    ok = SharedBatchSlots(shapes, batch_size=1, num_workers=2, slots_per_worker=3)
    assert ok.arrays["features"].is_shared() and ok.nbytes == 6 * 4 * 3 * 512 * 2048 * 2


def test_keeping_slot_batches_is_refused_not_silently_overwritten(cache):
    from latentwam.data import SharedBatchRetainedError

    path, _, _ = cache
    cfg = DataConfig(num_workers=1, start_method="forkserver", prefetch_factor=1, shared_batches=True)
    loader = build_loader(CacheDataset(str(path), np.arange(16)), EpochSampler(16, seed=0), batch_size=2, cfg=cfg,
                          device=torch.device("cpu"))
    with pytest.raises(SharedBatchRetainedError, match="still referenced.*clone"):
        list(loader)  # keeps every batch: the third would reuse the first's slot
    kept = []
    for b in loader:  # holding one batch at a time (and copies of what is kept) is fine
        kept.append(b["features"][:, 0].clone())
    assert len(kept) == 8


def test_cache_built_for_another_config_is_refused_naming_the_field(cache):
    path, _, _ = cache
    reader = CacheReader(path, images=False, features=False)
    exp = load_experiment("configs/demo.yaml")
    check_cache_compatible(str(path), reader.layout, reader.attrs, exp.data, exp.model)  # the demo config fits
    cases = {
        "model.world_model.frame_offsets": ["model.world_model.frame_offsets=[-3,0,2,4]"],
        "model.geometry.teacher_feature_dim": ["model.geometry.teacher_feature_dim=2048"],
        "data.cameras": ["data.cameras=[CAM_F0,CAM_L0,CAM_R0]"],
        "data.resize_hw": ["data.resize_hw=[256,512]"],
    }
    for field, overrides in cases.items():
        bad = load_experiment("configs/demo.yaml", overrides)
        with pytest.raises(CacheMismatchError, match=field.replace(".", r"\.")) as exc:
            check_cache_compatible(str(path), reader.layout, reader.attrs, bad.data, bad.model)
        assert [f[0] for f in exc.value.fields] == [field]
