"""One dataset folder: every path in it, every manifest record name, and the facts that
later stages read back from it. Nothing else builds a dataset path from strings.

    DATASET/
      manifest.json              stages, parameters, counts                  (Manifest)
      routes.parquet             planned routes                              collect
      attempts.parquet           the episode index: every expert attempt     collect
      index/EPISODE.json         per-episode attempts (the unit of resume)   collect
      episodes/EPISODE/          frames, actors, lights, route, episode.json collect, dagger:NAME
      maps/TOWN.lanes.parquet    static map geometry, once per town          collect
      split.json                 the route-level split                       tokenize
      tokenizers.json            the k-means tokenizers                      tokenize
      BEV/EPISODE.zarr           a BEV store (default BEV = bev)             rasterize:BEV
      savi/NAME/best.pt          a SAVi run (every run: best.pt, last.pt,    slots-train:NAME
                                 metrics.jsonl, result.json; stores.runs)
      slots/NAME/EPISODE.zarr    a slots store                               slots-extract:NAME
      carformer/NAME/best.pt     a CarFormer run                             train:NAME
      vqvae/NAME/best.pt         a VQ-VAE run                                vqvae-train:NAME
      results/                   evaluation results and videos               eval
      viz/                       `bevkit viz` pictures and videos (default)

Every name a user gives goes through `bevkit.stores.names` before it becomes a path or a
record name, so that none can leave the dataset folder.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

from bevkit.stores.io import TMP_PREFIX, file_hash, read_json
from bevkit.stores.manifest import MANIFEST, Manifest
from bevkit.stores.names import plain_name
from bevkit.stores.read import index_attempts, require
from bevkit.stores.runs import BEST, run_file
from bevkit.stores.schema import SchemaError

# Record names of the manifest (the stages' entries). Changing one orphans every dataset on
# disk that holds it: they are part of the format.
COLLECT = "collect"
TOKENIZE = "tokenize"
TRAIN = "train"  # the pipeline's [train] stage (each run has its own `train:NAME`)
DAGGER = "dagger"  # the pipeline's [dagger] stage (each round has its own `dagger:NAME`)
EVAL = "eval"

_BEV_STORE, _SAVI_RUN, _SLOTS_STORE = "BEV store name", "SAVi run name", "slots store name"
_RUN, _VQVAE_RUN, _ROUND = "run name", "VQ-VAE run name", "DAgger round name"


def split_record(record: str) -> tuple[str, str | None]:
    """A record name -> (its stage, the store, run or round it names, or None): the inverse of
    the functions below ("rasterize:bev" -> ("rasterize", "bev"), "collect" -> ("collect", None))."""
    stage, _, name = record.partition(":")
    return stage, name or None


def _record(stage: str, what: str):
    """The record-name function of a stage that names a store, run or round (`what`):
    NAME -> "STAGE:NAME", refusing a NAME that `plain_name` refuses."""
    def record(name: str) -> str:
        return f"{stage}:{plain_name(name, what)}"
    return record


rasterize_record = _record("rasterize", _BEV_STORE)
slots_record = _record("slots", "name")  # the pipeline's [slots] stage: both halves below, for one name
slots_train_record = _record("slots-train", _SAVI_RUN)
slots_extract_record = _record("slots-extract", _SLOTS_STORE)
train_record = _record(TRAIN, _RUN)
vqvae_train_record = _record("vqvae-train", _VQVAE_RUN)
dagger_record = _record(DAGGER, _ROUND)


def _finished_episodes(store: Path) -> list[str]:
    return sorted(p.name[:-len(".zarr")] for p in store.glob("*.zarr") if not p.name.startswith(TMP_PREFIX))


class Dataset:
    """A dataset folder (which need not exist yet): its paths, and what its manifest records of
    the stages and stores in it. Reading and writing the files themselves is the business of the
    store that owns each format (bevkit.raster.store, bevkit.slots.store, ...)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r})"

    # -------------------------------------------------------------------------- the manifest
    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def exists(self) -> bool:
        return self.manifest_path.exists()

    def manifest(self) -> Manifest:
        return Manifest.load(self.root)

    def collect_entry(self) -> dict:
        """The collect stage's manifest entry; SchemaError if the folder holds no collected episodes."""
        st = self.manifest().stage(COLLECT)
        if st is None or not self.attempts_path.exists():
            raise SchemaError(f"{self.root} holds no collected episodes (run `bevkit collect` first)")
        return st

    # -------------------------------------------------------------------------- collected data
    @property
    def routes_path(self) -> Path:
        return self.root / "routes.parquet"

    @property
    def attempts_path(self) -> Path:
        return self.root / "attempts.parquet"

    @property
    def index_dir(self) -> Path:
        return self.root / "index"

    def index_entry(self, episode: str) -> Path:
        return self.index_dir / f"{episode}.json"

    def index_entries(self) -> list[Path]:
        """Every finished per-episode index entry, sorted (collection writes one as each episode ends)."""
        return sorted(p for p in self.index_dir.glob("*.json") if not p.name.startswith(TMP_PREFIX))

    def index_attempts(self) -> list[dict]:
        """Every attempt of the index entries; Unreadable names a damaged entry."""
        return [a for p in self.index_entries() for a in index_attempts(p)]

    @property
    def episodes_dir(self) -> Path:
        return self.root / "episodes"

    def episode_dir(self, episode: str) -> Path:
        return self.episodes_dir / episode

    @property
    def maps_dir(self) -> Path:
        return self.root / "maps"

    def map_path(self, town: str) -> Path:
        return self.maps_dir / f"{town}.lanes.parquet"

    def stop_lines_path(self, town: str) -> Path:
        return self.maps_dir / f"{town}.stop_lines.parquet"

    def kept_episodes(self) -> list[str]:
        d = self.episodes_dir
        if not d.exists():
            return []
        return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(TMP_PREFIX))

    def episode_routes(self, dagger: Sequence[str] = ()) -> dict[str, str]:
        """kept episode -> its route id: the expert's episodes, and those of the DAgger rounds
        named in `dagger` (by default none, so a round leaves every user of the expert data as
        it was)."""
        out = {}
        for e in self.kept_episodes():
            path = self.episode_dir(e) / "episode.json"
            meta = require(path, read_json(path), {"route": dict}, "an episode's record")
            driver = meta.get("driver")
            if driver is None or driver.get("name") in dagger:
                out[e] = meta["route"]["route_id"]
        return out

    # -------------------------------------------------------------------------- tokenize
    @property
    def split_path(self) -> Path:
        return self.root / "split.json"

    @property
    def tokenizers_path(self) -> Path:
        return self.root / "tokenizers.json"

    # -------------------------------------------------------------------------- stores and runs
    def bev_dir(self, bev: str = "bev") -> Path:
        return self.root / plain_name(bev, _BEV_STORE)

    def bev_episode(self, bev: str, episode: str) -> Path:
        return self.bev_dir(bev) / f"{episode}.zarr"

    def bev_episodes(self, bev: str = "bev") -> list[str]:
        """The episodes the BEV store holds (finished writes only), sorted."""
        return _finished_episodes(self.bev_dir(bev))

    @property
    def savi_runs(self) -> Path:
        return self.root / "savi"

    def savi_dir(self, name: str = "default") -> Path:
        return self.savi_runs / plain_name(name, _SAVI_RUN)

    def savi_checkpoint(self, name: str = "default") -> Path:
        """The run's checkpoint to read: best.pt, or checkpoint.pt of a run made before that name."""
        return run_file(self.savi_dir(name), BEST)

    def savi_checkpoints(self) -> list[Path]:
        """Every SAVi run's checkpoint, sorted (where a slots store's SAVi is looked for)."""
        return [p for run in sorted(self.savi_runs.glob("*/")) if (p := run_file(run, BEST)).is_file()]

    def slots_dir(self, name: str = "default") -> Path:
        return self.root / "slots" / plain_name(name, _SLOTS_STORE)

    def slots_episode(self, name: str, episode: str) -> Path:
        return self.slots_dir(name) / f"{episode}.zarr"

    def slots_episodes(self, name: str = "default") -> list[str]:
        """The episodes the slots store holds (finished writes only), sorted."""
        return _finished_episodes(self.slots_dir(name))

    def carformer_dir(self, name: str) -> Path:
        return self.root / "carformer" / plain_name(name, _RUN)

    def carformer_checkpoint(self, name: str) -> Path:
        """The run's best checkpoint (what drives, forecasts and initialises fine-tuning)."""
        return self.carformer_dir(name) / BEST

    def vqvae_dir(self, name: str = "default") -> Path:
        return self.root / "vqvae" / plain_name(name, _VQVAE_RUN)

    def vqvae_checkpoint(self, name: str = "default") -> Path:
        """The run's checkpoint to read: best.pt, or checkpoint.pt of a run made before that name."""
        return run_file(self.vqvae_dir(name), BEST)

    def made_from(self, episode: str) -> list[Path]:
        """What the stores hold of one episode: its BEV in any BEV store, its slots in any slots store."""
        return sorted([*self.root.glob(f"*/{episode}.zarr"), *self.root.glob(f"slots/*/{episode}.zarr")])

    @property
    def results_dir(self) -> Path:
        return self.root / "results"

    @property
    def viz_dir(self) -> Path:
        """Where `bevkit viz` writes by default."""
        return self.root / "viz"

    def drive_result(self, benchmark: str, variant: str, suffix: str = ".json") -> Path:
        """One drive evaluation's results (.json, .md: `bevkit.eval.report`)."""
        return self.results_dir / f"drive-{benchmark}-{variant}{suffix}"

    def drive_results(self, benchmark: str) -> list[Path]:
        """Every variant's drive results on `benchmark` (and on benchmarks whose name extends it:
        the reader compares the recorded benchmark), sorted."""
        return sorted(self.results_dir.glob(f"drive-{benchmark}-*.json"))

    def drive_summary(self, benchmark: str, suffix: str = ".md") -> Path:
        """All variants evaluated on `benchmark` so far: their table (.md) and bars (.png)."""
        return self.results_dir / f"drive-{benchmark}{suffix}"

    def forecast_result(self, run: str, horizon: int, split: str = "test", suffix: str = ".json") -> Path:
        """One run's forecast evaluation (.json, .md); the test split's is the table of record
        (the eval stage writes it), another split's sits beside it."""
        return self.results_dir / (f"forecast-{run}-t{horizon}" + ("" if split == "test" else f"-{split}") + suffix)

    def timing_result(self, suffix: str = ".json") -> Path:
        """The timing table of the evaluated models (.json, .md)."""
        return self.results_dir / f"timing{suffix}"

    def drive_videos(self, benchmark: str, variant: str) -> Path:
        """Where `eval drive --video` writes a variant's videos on a benchmark (the variant's
        user-given name is checked where it is given: DriveConfig)."""
        return self.results_dir / "videos" / f"drive-{benchmark}-{variant}"

    # -------------------------------------------------------------------------- recorded facts
    def raster_params(self, bev: str = "bev") -> dict:
        """The raster parameters the BEV store DATASET/BEV was written with, as its stage recorded
        them (`RasterConfig.from_params` reads them): whatever rasterises for a model trained on the
        store (live driving, a DAgger round) uses these, never defaults."""
        st, where = self.manifest().stage(rasterize_record(bev)), self.bev_dir(bev)
        if not where.is_dir():
            raise SchemaError(f"{where}: no BEV store (run `bevkit rasterize {self.root}` first)")
        if st is None:
            raise SchemaError(f"{where}: the manifest does not record the raster parameters of this BEV store "
                              f"(write it with `bevkit rasterize`)")
        return st["params"]

    def slots_extraction(self, slots_name: str = "default") -> dict:
        """How the slots store DATASET/slots/NAME was extracted: the SAVi checkpoint's hash
        (`checkpoint`), the BEV store it read (`bev`) and whether under bf16 (`bf16`)."""
        st, where = self.manifest().stage(slots_extract_record(slots_name)), self.slots_dir(slots_name)
        if not where.is_dir():
            raise SchemaError(f"{where}: no slots store (run `bevkit slots extract` first)")
        if st is None:
            raise SchemaError(f"{where}: the manifest does not record which SAVi checkpoint extracted these slots "
                              f"(extract them with `bevkit slots extract`)")
        return st["params"]

    def savi_of_slots(self, slots_name: str = "default") -> tuple[Path, bool]:
        """The SAVi checkpoint the slots store was extracted with (found among
        DATASET/savi/*/best.pt by its hash) and whether extraction ran under bf16."""
        done = self.slots_extraction(slots_name)
        for path in self.savi_checkpoints():
            if file_hash(path) == done["checkpoint"]:
                return path, bool(done.get("bf16", False))
        raise SchemaError(f"no SAVi checkpoint under {self.savi_runs} matches the slots store "
                          f"{self.slots_dir(slots_name)} (checkpoint {done['checkpoint']}); pass --savi PATH")

    def check_savi_of_slots(self, path: Path, slots_name: str = "default") -> bool:
        """A SAVi checkpoint given by hand must be the one the slots were extracted with;
        -> whether extraction ran under bf16 (the live encoder does the same)."""
        if not Path(path).is_file():
            raise SchemaError(f"{path}: no such SAVi checkpoint (`bevkit slots train` makes one)")
        done, digest = self.slots_extraction(slots_name), file_hash(path)
        if digest != done["checkpoint"]:
            raise SchemaError(f"SAVi checkpoint {path} ({digest}) is not the one the slots store "
                              f"{self.slots_dir(slots_name)} was extracted with ({done['checkpoint']})")
        return bool(done.get("bf16", False))

    def dagger_inputs(self, names: Iterable[str]) -> dict[str, str]:
        """Each DAgger round's parameter hash: a redone round makes the runs trained on it stale."""
        manifest, out = self.manifest(), {}
        for n in names:
            st = manifest.stage(dagger_record(n))
            if st is None or st.get("status") != "complete":
                raise SchemaError(f"{self.root} has no complete DAgger round {n!r} "
                                  f"(run `bevkit dagger {self.root} --name {n} ...`)")
            out[n] = st["params_hash"]
        return out


__all__ = ["COLLECT", "DAGGER", "EVAL", "TOKENIZE", "TRAIN", "Dataset", "dagger_record", "rasterize_record",
           "slots_extract_record", "slots_record", "slots_train_record", "split_record", "train_record", "vqvae_train_record"]
