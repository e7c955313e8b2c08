"""The trainer's data path: per-rank sampler, by-log validation split, batch reads, spawn workers, and the
refusal of a cache built for another config."""

from __future__ import annotations

import logging
import math
import os
import re

import numpy as np
import pytest
import torch

from cache.reader import CacheReader
from latentwam.cache_fit import CacheMismatchError, check_cache_compatible
from latentwam.config import DataConfig, load_experiment
from latentwam.dataset import CacheDataset, build_loader
from latentwam.sampling import EpochSampler, split_by_log
from wamcore.config import ConfigError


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


def test_batch_read_equals_per_sample_reads_with_few_storage_calls(trainer_cache):
    path, _, _ = trainer_cache
    ds = CacheDataset(str(path), [0, 1, 2, 3])
    batch = ds.__getitems__([0, 1, 2, 3])
    reads = ds.reader.storage_reads
    assert reads <= 2 * 2  # images + features, one slice per contiguous run of frames (a sample spans 12 frames)
    for i in range(4):
        single = ds[i]
        for k, v in single.items():
            np.testing.assert_array_equal(batch[k][i], v, err_msg=k)
    assert batch["images"].shape[:3] == (4, 4, 3) and batch["features"].shape[-1] == 64


@pytest.mark.slow
def test_spawn_worker_loader_matches_main_process(trainer_cache):
    path, _, _ = trainer_cache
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


@pytest.mark.slow
@pytest.mark.parametrize("workers,prefetch", [(1, 1), (2, 2)])
def test_shared_slot_loader_gives_the_plain_loaders_batches_for_every_epoch(trainer_cache, workers, prefetch):
    """Workers read into shared slots and send slot numbers; the batches are those of the DataLoader's own
    transfer (values, order, the short last batch), epoch after epoch with persistent workers."""
    from latentwam.shared_slots import SlotLoader

    path, _, _ = trainer_cache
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
    from latentwam.shared_slots import SharedBatchSlots

    shapes = {"features": ((4, 3, 512, 2048), np.dtype(np.float16))}  # 25 MB per sample
    st = os.statvfs("/dev/shm")
    free_samples = st.f_bavail * st.f_frsize // (4 * 3 * 512 * 2048 * 2)
    with pytest.raises(ConfigError, match=r"data.shared_batches.*GiB of shared memory.*--shm-size"):
        SharedBatchSlots(shapes, batch_size=int(free_samples) + 1, num_workers=1, slots_per_worker=1)
    ok = SharedBatchSlots(shapes, batch_size=1, num_workers=2, slots_per_worker=3)
    assert ok.arrays["features"].is_shared() and ok.nbytes == 6 * 4 * 3 * 512 * 2048 * 2


def test_slot_count_is_the_most_that_fit_in_the_ranks_share_of_the_node_budget():
    from latentwam.shared_slots import plan_slots

    def plan(budget, lws=1, workers=2, prefetch=2, **kw):
        p = plan_slots(budget, local_world_size=lws, slot_bytes=100, num_workers=workers, prefetch_factor=prefetch,
                       **kw)
        return p.slots_per_worker, p.prefetch_factor

    # 2 workers x 100-byte slots, prefetch 2: 3 slots per worker (600 bytes) when they fit, never more.
    assert plan(600) == (3, 2) and plan(10_000) == (3, 2) and plan(math.inf) == (3, 2)
    assert plan(599) == (2, 1)  # 2 slots work with a prefetch of 1
    assert plan(399) == (0, 2)  # not even 2 slots: the DataLoader's own transfer at the configured prefetch
    assert plan_slots(399, local_world_size=1, slot_bytes=100, num_workers=2, prefetch_factor=2).min_bytes == 400
    assert plan(2400, lws=4) == (3, 2) and plan(2400, lws=8) == (0, 2)  # the node's ranks split the budget
    assert plan(10_000, lws=4, free_bytes=1200) == (0, 2)  # and the free space: 1200 / 4 < 2 slots
    assert plan(1000, held_bytes=300) == (3, 2) and plan(1000, held_bytes=500) == (2, 1)  # other loaders' slots
    # One unpinned worker: the batch its caller still holds is its own, one slot more; pinned copies it out.
    assert plan(400, workers=1) == (4, 2) and plan(300, workers=1) == (3, 1) and plan(299, workers=1) == (0, 2)
    assert plan(300, workers=1, pin=True) == (3, 2) and plan(200, workers=1, pin=True) == (2, 1)
    # The paper config (8 workers, 16 x 28.8 MB micro-batches): a 2 TiB node's 1 TiB /dev/shm at the default
    # half gives each of 8 ranks 64 GiB, room for 3 slots per worker (11.05 GB); a container's 2 GiB does not.
    one = 16 * (4 * 3 * 224 * 448 * 3 + 4 * 3 * 512 * 2048 * 2)
    paper = lambda budget: plan_slots(budget, local_world_size=8, slot_bytes=one, num_workers=8,
                                      prefetch_factor=2)
    assert paper(0.5 * 2**40).slots_per_worker == 3 and paper(0.5 * 2 * 2**30).slots_per_worker == 0


def test_shm_budget_must_be_positive():
    with pytest.raises(ConfigError, match="data.shm_budget_gb"):
        DataConfig(shm_budget_gb=0)
    assert DataConfig(shm_budget_gb=0.5).shm_budget_gb == 0.5 and DataConfig().shm_budget_gb is None


@pytest.fixture
def fresh_slot_accounting(monkeypatch):
    """No slots of other tests counted against the budget, no warning already said by them."""
    import weakref

    import latentwam.shared_slots as shared_slots

    monkeypatch.setattr(shared_slots, "_LIVE_SLOTS", weakref.WeakSet())
    monkeypatch.setattr(shared_slots, "_WARNED", set())
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)


@pytest.mark.slow
def test_budgets_too_small_for_the_slots_lower_the_prefetch_or_fall_back_with_one_line_and_same_batches(
        trainer_cache, caplog, monkeypatch, fresh_slot_accounting):
    """Through the real loader: a budget of 1 KiB falls back to the DataLoader's own transfer and says so in
    one line (once, however many loaders); 4 local ranks splitting room for 4.5 slots per rank get 2 slots
    at prefetch 1. Every way gives the batches of the full slot path, epoch after epoch."""
    from latentwam.shared_slots import SlotLoader, size_slots, slot_bytes

    path, _, _ = trainer_cache
    ds_n = 10
    one = slot_bytes(CacheDataset(str(path)).slot_shapes(), 4)
    base = DataConfig(num_workers=2, start_method="forkserver", prefetch_factor=2, shared_batches=True)
    tiny = DataConfig(**{**base.__dict__, "shm_budget_gb": 2**-20})
    split = DataConfig(**{**base.__dict__, "shm_budget_gb": 4 * 2 * 2.25 * one / 2**30})
    cpu = torch.device("cpu")

    def make(cfg):
        sampler = EpochSampler(ds_n, seed=4, epoch_length=ds_n)
        return build_loader(CacheDataset(str(path), np.arange(ds_n)), sampler, batch_size=4, cfg=cfg, device=cpu,
                            drop_last=False), sampler

    def warnings() -> list[str]:
        said = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        caplog.clear()
        return said

    loaders = {"fallback": make(tiny), "fallback again": make(tiny)}
    err = warnings()
    assert len(err) == 1, err
    assert re.fullmatch(r"data\.shared_batches is off for this run .*need at least 0\.\d\d GiB of /dev/shm "
                        r"per rank \(2 workers x 2 slots x [\d.]+ MB micro-batch\) but this rank's share is 0\.00 GiB "
                        r"\(data\.shm_budget_gb 9\.53674e-07 GiB / LOCAL_WORLD_SIZE 1\); raise data\.shm_budget_gb or "
                        r"/dev/shm \(docker: --shm-size\)", err[0]), err[0]
    assert not isinstance(loaders["fallback"][0], SlotLoader)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    loaders["4 local ranks"] = make(split)
    assert loaders["4 local ranks"][0].slots.slots_per_worker == 2 and loaders["4 local ranks"][0].prefetch_factor == 1
    err = warnings()
    assert len(err) == 1 and err[0].startswith("data.prefetch_factor lowered from 2 to 1 for this loader: "
                                               "2 shared batch slots per worker fit"), err
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")  # room for 1.1 slots: not enough
    assert size_slots(CacheDataset(str(path)), batch_size=4, cfg=split, pin=False).slots_per_worker == 0
    # 2 local ranks: room for 4.5 slots per worker, less the 2 x 2 this process holds already (a train loader
    # beside a val loader): 2.5.
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert size_slots(CacheDataset(str(path)), batch_size=4, cfg=split, pin=False).slots_per_worker == 2
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    loaders["slots"] = make(base)
    assert loaders["slots"][0].slots.slots_per_worker == 3 and loaders["slots"][0].prefetch_factor == 2
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "0")
    with pytest.raises(ConfigError, match="LOCAL_WORLD_SIZE"):
        make(base)
    for epoch in range(2):
        got = {}
        for name, (loader, sampler) in loaders.items():
            sampler.set_state(epoch, 0)
            got[name] = [{k: v.clone() for k, v in b.items()} for b in loader]  # copies: slots are reused
        assert [len(b["sample_index"]) for b in got["slots"]] == [4, 4, 2]
        for name in loaders:
            assert len(got[name]) == 3 and all(set(a) == set(b) for a, b in zip(got[name], got["slots"]))
            for a, b in zip(got[name], got["slots"]):
                for k in a:
                    assert torch.equal(a[k], b[k]), (name, epoch, k)


@pytest.mark.slow
def test_a_slot_batch_stays_intact_while_the_caller_holds_the_next(trainer_cache, fresh_slot_accounting):
    """The fewest slots the loader takes (slots_needed) still leave the previous batch unchanged while the
    caller works on the next one, with the workers given time to fill every slot they may."""
    import time

    from latentwam.shared_slots import slots_needed

    path, _, _ = trainer_cache
    for workers, prefetch in ((1, 2), (2, 2), (2, 1)):
        cfg = DataConfig(num_workers=workers, prefetch_factor=prefetch, start_method="forkserver")
        loader = build_loader(CacheDataset(str(path), np.arange(16)), EpochSampler(16, seed=1), batch_size=2,
                              cfg=cfg, device=torch.device("cpu"))
        assert loader.slots.slots_per_worker == slots_needed(prefetch, workers) == prefetch + (2 if workers == 1 else 1)
        prev = kept = None
        n = 0
        for b in loader:
            time.sleep(0.05)  # the workers run ahead as far as the DataLoader lets them
            if prev is not None:
                for k in kept:
                    assert torch.equal(prev[k], kept[k]), (workers, prefetch, n, k)
            prev, kept = b, {k: b[k].clone() for k in ("images", "features")}
            n += 1
        assert n == 8
        del loader, prev, b


@pytest.mark.slow
def test_keeping_slot_batches_is_refused_not_silently_overwritten(trainer_cache):
    from latentwam.shared_slots import SharedBatchRetainedError

    path, _, _ = trainer_cache
    cfg = DataConfig(num_workers=1, start_method="forkserver", prefetch_factor=1, shared_batches=True)
    loader = build_loader(CacheDataset(str(path), np.arange(16)), EpochSampler(16, seed=0), batch_size=2, cfg=cfg,
                          device=torch.device("cpu"))
    with pytest.raises(SharedBatchRetainedError, match="still referenced.*clone"):
        list(loader)  # keeps every batch: the third would reuse the first's slot
    kept = []
    for b in loader:  # holding one batch at a time (and copies of what is kept) is fine
        kept.append(b["features"][:, 0].clone())
    assert len(kept) == 8


def test_cache_built_for_another_config_is_refused_naming_the_field(trainer_cache):
    path, _, _ = trainer_cache
    reader = CacheReader(path, images=False, features=False)
    exp = load_experiment("configs/demo.yaml")
    check_cache_compatible(str(path), reader.layout, exp.model)  # the demo config fits
    cases = {  # config field: (override, the cache's value the error names)
        "model.world_model.frame_offsets": ("model.world_model.frame_offsets=[-3,0,2,4]", "[-3, 0, 4, 8]"),
        "model.geometry.teacher_feature_dim": ("model.geometry.teacher_feature_dim=2048", "64"),
        "model.num_cameras": ("model.num_cameras=2", "3"),
        "model.encoder.crop_hw": ("model.encoder.crop_hw=[224,434]", "[224, 448]"),
    }
    for field, (override, cache_value) in cases.items():
        bad = load_experiment("configs/demo.yaml", [override])
        with pytest.raises(CacheMismatchError, match=field.replace(".", r"\.")) as exc:
            check_cache_compatible(str(path), reader.layout, bad.model)
        assert [f[0] for f in exc.value.fields] == [field]
        assert f"cache {cache_value}" in str(exc.value)


_FORKSERVER_PROBE = '''
import os, sys
import torch
from latentwam.config import DataConfig
from latentwam.dataset import build_loader
from probe_dataset import Ones


def forkserver_maps():
    """The memory maps of this process's forkserver (its child whose command line names forkserver_main)."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = open(f"/proc/{pid}/stat").read()
            cmdline = open(f"/proc/{pid}/cmdline").read()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid() and "forkserver" in cmdline:
            return open(f"/proc/{pid}/maps").read()
    raise SystemExit("no forkserver child found")


if __name__ == "__main__":
    cfg = DataConfig(num_workers=1, start_method="forkserver", persistent_workers=False, pin_memory=False)
    loader = build_loader(Ones(), None, batch_size=2, cfg=cfg, device=torch.device("cpu"), drop_last=False)
    assert next(iter(loader))["x"].shape == (2, 1)
    print("libtorch" in forkserver_maps())
'''


@pytest.mark.slow
def test_the_forkserver_has_torch_loaded_before_it_forks_a_worker(tmp_path):
    """A DataLoader worker forked from the forkserver finds torch already imported (it would otherwise import
    it again, ~1.3 s each): the forkserver process itself has libtorch mapped."""
    import subprocess
    import sys

    (tmp_path / "probe_dataset.py").write_text(
        "import numpy as np\nimport torch\n\n\nclass Ones(torch.utils.data.Dataset):  # batches as CacheDataset's\n"
        "    def __len__(self):\n        return 4\n\n"
        "    def __getitems__(self, indices):\n        return {'x': np.ones((len(indices), 1), np.float32)}\n")
    (tmp_path / "probe.py").write_text(_FORKSERVER_PROBE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, str(tmp_path / "probe.py")], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True"
