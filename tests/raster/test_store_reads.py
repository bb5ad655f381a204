"""BEVStore.read through its cache of decoded chunks gives what zarr reads from the store itself."""
import numpy as np
import pytest
import zarr

from bevkit.raster.bev import pack_bev
from bevkit.raster.render import EpisodeRaster
from bevkit.raster.store import CHUNK, BEVStore, ChunkCache, unpack_bev, write_episode

FRAMES = 150  # [frames] two whole chunks and a short last one
H = W = 32  # [px]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("bevreads")
    rng = np.random.default_rng(3)
    for e, count in (("ep-a", FRAMES), ("ep-b", 20)):
        raster = EpisodeRaster(packed=pack_bev((rng.random((count, 8, H, W)) < 0.2).astype(np.uint8)),
                               savi=rng.integers(0, 15, (count, H, W), dtype=np.uint8),
                               instances=rng.integers(0, 9, (count, H, W), dtype=np.uint8))
        write_episode(root / "bev" / f"{e}.zarr", raster, {})
    return root


def zarr_read(root, episode, name, frames):
    """The store's array read straight through zarr: what BEVStore.read returns, still packed."""
    a = zarr.open_group(root / "bev" / f"{episode}.zarr", mode="r")[name]
    return a.get_orthogonal_selection((frames,)) if isinstance(frames, np.ndarray) else a[frames]


SELECTIONS = [0, 63, 64, FRAMES - 1, -1, -FRAMES, np.int64(100), slice(5, 6), slice(60, 70), slice(None),
              slice(140, None), slice(-3, None), slice(10, 40, 3), slice(7, 7), slice(0, CHUNK),
              np.array([149, 3, 3, 70, 0]), np.array([-1, 64]), np.array([], np.int64), np.arange(0, 150, 2)]


@pytest.mark.parametrize("frames", SELECTIONS, ids=repr)
def test_reads_equal_zarr(store, frames):
    bev = BEVStore(store, cache_bytes=3 * CHUNK * 8 * H * W // 8)  # room for 3 bev chunks: some drop out
    for _ in range(2):  # the second read comes from the cache where the first filled it
        got = bev.read("ep-a", frames, ("bev_packed", "savi", "instances", "bev"))
        for name in ("bev", "savi", "instances"):
            want = zarr_read(store, "ep-a", name, frames)
            assert got[f"{name}_packed" if name == "bev" else name].dtype == want.dtype
            np.testing.assert_array_equal(got[f"{name}_packed" if name == "bev" else name], want)
        np.testing.assert_array_equal(got["bev"], unpack_bev(zarr_read(store, "ep-a", "bev", frames), H, W))
    assert bev.cache.bytes <= bev.cache.max_bytes


def test_random_reads_stay_equal_as_chunks_drop_out(store):
    bev = BEVStore(store, cache_bytes=2 * CHUNK * 8 * H * W // 8)
    rng = np.random.default_rng(0)
    for _ in range(200):
        e = "ep-a" if rng.random() < 0.8 else "ep-b"
        f = int(rng.integers(FRAMES if e == "ep-a" else 20))
        np.testing.assert_array_equal(bev.read(e, f, ("bev_packed",))["bev_packed"], zarr_read(store, e, "bev", f))
    assert 0 < bev.cache.bytes <= bev.cache.max_bytes


def test_returned_frames_are_copies(store):
    bev = BEVStore(store)
    first = bev.read("ep-a", 5, ("savi",))["savi"]
    first[:] = 255
    np.testing.assert_array_equal(bev.read("ep-a", 5, ("savi",))["savi"], zarr_read(store, "ep-a", "savi", 5))


def test_out_of_range_frames_fail_as_zarr_does(store):
    bev = BEVStore(store)
    for frames in (FRAMES, -FRAMES - 1, np.array([0, FRAMES])):
        with pytest.raises(IndexError):
            bev.read("ep-a", frames, ("savi",))


def test_cache_drops_least_recently_used():
    cache = ChunkCache(max_bytes=300)
    for k in "abc":
        cache.get((k,), lambda: np.zeros(100, np.uint8))
    cache.get(("a",), lambda: pytest.fail("a is cached"))
    cache.get(("d",), lambda: np.zeros(100, np.uint8))  # drops b, the least recently used
    loads = []
    cache.get(("b",), lambda: loads.append("b") or np.zeros(100, np.uint8))
    assert loads == ["b"] and cache.bytes == 300
    cache.get(("big",), lambda: np.zeros(400, np.uint8))  # larger than the budget: returned, not kept
    assert cache.bytes == 300


def test_whole_chunks_and_short_episodes_are_read_past_the_cache(store):
    """Reading everything (or a chunk's worth) gains nothing from keeping it decoded."""
    bev = BEVStore(store)
    for episode, frames in (("ep-a", slice(None)), ("ep-a", slice(3, 3 + CHUNK)), ("ep-b", slice(None))):
        np.testing.assert_array_equal(bev.read(episode, frames, ("savi",))["savi"],
                                      zarr_read(store, episode, "savi", frames))
    assert bev.cache.bytes == 0
    bev.read("ep-b", slice(2, 4), ("savi",))
    assert bev.cache.bytes == 20 * H * W  # the short episode's one chunk
