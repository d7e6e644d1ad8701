"""Where every artifact of a catalog lives: the one owner of file names under the data root.

`CatalogLayout` holds the catalog's stage folders (from data_catalog.yaml's `layout`) and names every file
a stage writes and another reads (the SMS table, the report page, the asset index, the reconstruction and
pose outputs), so that no name is spelled in two places.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# The stage folders of a catalog (data_catalog.yaml `layout`); {catalog} is replaced by its name.
DEFAULT_LAYOUT = {
    "raw": "01_raw/{catalog}",
    "store": "02_store/{catalog}.zarr",
    "models": "03_models/{catalog}",
    "assets": "04_assets/{catalog}",
    "reports": "05_reports/{catalog}",
}


@dataclass(frozen=True)
class PoseFiles:
    """The outputs of a pose interpolation (catalog-independent: any folder)."""

    folder: Path

    @property
    def table(self) -> Path:
        """The bare Markdown table of volume ratios (the HTML report embeds it)."""
        return self.folder / "volume.md"

    @property
    def plot(self) -> Path:
        return self.folder / "volume_ratio.png"

    @property
    def notes(self) -> Path:
        return self.folder / "notes.md"

    @property
    def record(self) -> Path:
        return self.folder / "volume.json"

    def frames(self, method: str) -> Path:
        return self.folder / method


@dataclass(frozen=True)
class ReconstructionFiles:
    """The outputs of a reconstruction run, replaced as a whole."""

    folder: Path

    @property
    def table(self) -> Path:
        """The bare Markdown table of scores (the HTML report embeds it)."""
        return self.folder / "metrics.md"

    @property
    def notes(self) -> Path:
        return self.folder / "notes.md"

    @property
    def record(self) -> Path:
        return self.folder / "metrics.json"

    def best_mesh(self, observation: str) -> Path:
        return self.folder / "meshes" / f"{observation}.ply"

    def candidate_mesh(self, observation: str, rank: int, template: str) -> Path:
        return self.folder / "meshes" / observation / f"rank{rank}__{template}.ply"


@dataclass(frozen=True)
class CatalogLayout:
    """The folders of one catalog and the names of the files in them."""

    raw: Path
    store: Path
    models: Path
    assets: Path
    reports: Path
    root: Path | None = None  # the data root every folder lies in

    @property
    def store_lock(self) -> Path:
        return self.store.with_name(self.store.name + ".lock")

    @property
    def prefect_home(self) -> Path:
        """PREFECT_HOME of the Prefect server a command on this catalog starts (its own database)."""
        return (self.root or self.store.parent) / ".prefect" / self.store.name.removesuffix(".zarr")

    def model_run(self, key: str) -> Path:
        """The training run folder of a model keyed `key` (checkpoints, resumable)."""
        return self.models / f"run-{key[:16]}"

    def latent_table(self, key: str) -> Path:
        return self.models / f"latents-{key[:16]}.npz"

    def asset_file(self, target: str, asset_id: str, fmt: str) -> Path:
        return self.assets / target / f"{asset_id}.{fmt}"

    @property
    def library_index(self) -> Path:
        """The asset index as CSV (a Parquet twin lies beside it)."""
        return self.assets / "library.csv"

    @property
    def sms_table(self) -> Path:
        return self.reports / "sms.md"

    @property
    def sms_json(self) -> Path:
        return self.reports / "sms.json"

    @property
    def correspondence_error(self) -> Path:
        """Dense correspondence error against ground truth, when the catalog has it:
        {"canonical": {"mean_error", "within": {...}, "curve": {"threshold", "share"}}, "original": {...}}."""
        return self.reports / "correspondence.json"

    @property
    def report_page(self) -> Path:
        return self.reports / "report.html"

    def rendering(self, shape_id: str) -> Path:
        return self.reports / "renderings" / f"canonical_{shape_id}.png"

    @property
    def runs(self) -> Path:
        """One JSON record per pipeline run."""
        return self.reports / "runs"

    @property
    def reconstruction(self) -> ReconstructionFiles:
        return ReconstructionFiles(self.reports / "reconstruction")

    @property
    def pose(self) -> PoseFiles:
        return PoseFiles(self.reports / "pose")
