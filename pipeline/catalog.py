"""The one module that reads data_catalog.yaml.

A catalog file names shape catalogs (where the shapes come from, their label names, stage options) and
says where every artifact goes (`pipeline.layout`). Everything else asks the parsed `Catalog` for paths
and settings; nothing else builds them. A file is parsed once per process and content (a second load of
the unchanged file returns the first parse), and every section is validated then: `sections` maps each
stage section a catalog entry may hold to the config class that reads it (the stage registry passes
them); any other key is refused. Malformed input raises CatalogError (a ConfigError) naming the entry
and the key.

File format (see data_catalog.yaml at the project root for the documented default)::

    data_root: data                  # relative to this file; every artifact lives under it
    layout:                          # optional; {catalog} is replaced by the catalog's name
      raw: 01_raw/{catalog}
      store: 02_store/{catalog}.zarr
      ...
    catalogs:
      NAME:
        source: {kind: procedural, family: chair, count: 40, seed: 0}
        # or   {kind: directory, path: 01_raw/my_chairs, glob: "**/*.obj", labels: auto}
        #      (allow_empty: true to accept a folder with no mesh, with a warning)
        label_names: [seat, back, leg, arm]   # optional for procedural (the family's names)
        preprocess: {simplify_ratio: 0.1}     # optional, one section per stage that has options
        train: {...}
"""

from __future__ import annotations

import functools
import hashlib
import re
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from pipeline.config import load_section
from pipeline.errors import CatalogError
from pipeline.layout import DEFAULT_LAYOUT, CatalogLayout
from pipeline.mesh_io import find_label_file
from pipeline.readers import MESH_SUFFIXES

LABEL_MODES = ("auto", "none")
SOURCE_KINDS = ("directory", "procedural")
NO_SECTIONS: Mapping[str, type] = MappingProxyType({})

_TOP_KEYS = {"data_root", "layout", "catalogs"}
_ENTRY_KEYS = {"source", "label_names", "description"}
_SOURCE_KEYS = {
    "directory": {"kind", "path", "glob", "labels", "allow_empty"},
    "procedural": {"kind", "family", "count", "seed"},
}
_SAFE_ID = re.compile(r"[^A-Za-z0-9_.-]+")
# A shape id keeps the letters and digits of any script (`椅子1`), "_", "." and "-" of its file's path.
_ID_UNSAFE = re.compile(r"[^\w.-]+")


@dataclass(frozen=True)
class ShapeEntry:
    """One shape of a catalog, before any processing.

    Exactly one of `mesh_path` (directory sources) and `procedural` (family, index, seed) is set.
    """

    shape_id: str
    mesh_path: Path | None = None
    label_path: Path | None = None
    procedural: tuple[str, int, int] | None = None
    refused: str = ""  # why the file is not read (a link out of the data root): the shape's failure

    @property
    def source(self) -> str:
        """Human-readable origin, used in every error and failure record."""
        if self.mesh_path is not None:
            return str(self.mesh_path)
        family, index, seed = self.procedural
        return f"procedural:{family}/{index}?seed={seed}"

    def content_hash(self, salt: str = "") -> str:
        """sha256 of what defines the shape's raw data (file bytes, or generator parameters) plus `salt`.

        A copy of a file at another path hashes the same; any change of its bytes (or its label file's)
        changes the hash.
        """
        digest = hashlib.sha256()
        if self.refused:
            digest.update(f"<refused: {self.refused}>".encode())  # never read: it may lie anywhere
        elif self.mesh_path is not None:
            for path in (self.mesh_path, self.label_path):
                if path is None:
                    digest.update(b"<no file>")
                    continue
                try:
                    with open(path, "rb") as handle:
                        for block in iter(lambda: handle.read(1 << 20), b""):
                            digest.update(block)
                except OSError as exc:
                    # An unreadable file still gets a key (of its error), so it is recorded as a failure
                    # by the stage rather than crashing the listing.
                    digest.update(f"<unreadable: {exc}>".encode())
        else:
            digest.update(repr(self.procedural).encode())
        digest.update(salt.encode())
        return digest.hexdigest()


@dataclass(frozen=True)
class Catalog:
    """A named shape catalog and the paths of all its artifacts."""

    name: str
    source: dict[str, Any]
    label_names: tuple[str, ...]
    layout: CatalogLayout
    settings: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    @property
    def store_path(self) -> Path:
        return self.layout.store

    def config(self, section: str) -> Any:
        """The validated config of a stage section (its defaults when the entry has none)."""
        if section not in self.settings:
            raise CatalogError(f"catalog {self.name!r} has no section {section!r}; known: {sorted(self.settings)}")
        return self.settings[section]

    def list_shapes(self) -> list[ShapeEntry]:
        """Every shape of the catalog, sorted by id. Raises CatalogError for a missing folder, or an empty one
        (unless `allow_empty`). Files whose names map to one id all get distinct ids (`_distinct_ids`); a
        file (or label file) that is a link to outside the data root is listed, refused (its failure)."""
        if self.source["kind"] == "procedural":
            family, count, seed = self.source["family"], self.source["count"], self.source["seed"]
            return [
                ShapeEntry(shape_id=f"{family}_{index:04d}", procedural=(family, index, seed)) for index in range(count)
            ]
        folder: Path = self.source["path"]
        if not folder.is_dir():
            raise CatalogError(f"catalog {self.name!r}: source folder {folder} does not exist")
        meshes = [
            path
            for path in sorted(folder.glob(self.source["glob"]))
            if path.suffix.lower() in MESH_SUFFIXES and not path.is_dir() and (path.is_file() or path.is_symlink())
        ]
        if not meshes and not self.source.get("allow_empty"):
            raise CatalogError(
                f"catalog {self.name!r}: no mesh file ({', '.join(MESH_SUFFIXES)}) in {folder} matches glob "
                f"{self.source['glob']!r}; set `allow_empty: true` in its source if that is expected"
            )
        relatives = [path.relative_to(folder) for path in meshes]
        entries = []
        for shape_id, mesh_path in zip(_distinct_ids(relatives), meshes, strict=True):
            label_path = find_label_file(mesh_path) if self.source["labels"] == "auto" else None
            root = self.layout.root
            refused = _outside_root(mesh_path, root, "the file") or _outside_root(label_path, root, "its label file")
            entries.append(ShapeEntry(shape_id, mesh_path, label_path, refused=refused))
        return sorted(entries, key=lambda entry: entry.shape_id)


def _distinct_ids(relatives: list[Path]) -> list[str]:
    """A shape id per file (its path inside the folder, "__" between folders). Files whose names map to
    one id (`a.obj` and `a.ply`, `a b.obj` and `a_b.obj`) all get their file type appended (`a__obj`,
    `a__ply`), and those that still clash a short hash of their path: ids stay distinct and stable."""
    bases = [_ID_UNSAFE.sub("_", "__".join(rel.with_suffix("").parts)) for rel in relatives]
    ids = list(bases)
    for tag in (lambda rel: rel.suffix.lower().lstrip("."), lambda rel: hashlib.sha256(str(rel).encode()).hexdigest()):
        counts = Counter(ids)
        ids = [f"{bases[k]}__{tag(relatives[k])[:8]}" if counts[i] > 1 else i for k, i in enumerate(ids)]
    return ids


def _outside_root(path: Path | None, root: Path | None, what: str) -> str:
    """Why `path` may not be read (a link, or a link of a folder, to outside the data root), or ""."""
    if path is None or root is None:
        return ""
    resolved = path.resolve()
    if resolved.is_relative_to(root):
        return "" if resolved.exists() else f"{what} {path.name} is a link to {resolved}, which does not exist"
    return f"{what} {path.name} is a link to {resolved}, outside the data root {root}: not read"


def _require_mapping(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise CatalogError(f"{where}: expected a mapping, got {type(value).__name__}")
    return value


def _check_keys(mapping: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(map(str, mapping)) - allowed)
    if unknown:
        raise CatalogError(f"{where}: unknown key(s) {unknown}; valid keys are {sorted(allowed)}")


def _inside(path: Path, root: Path, where: str) -> Path:
    resolved = path.resolve()
    if not resolved.is_relative_to(root):
        raise CatalogError(f"{where}: path {path} escapes the data root {root}")
    return resolved


def _procedural_label_names(family: str) -> tuple[str, ...]:
    # Imported lazily: the generator pulls in the geometry stack, which reading a catalog does not need.
    from pipeline.shapes.procedural import LABEL_NAMES

    if family not in LABEL_NAMES:
        raise CatalogError(f"unknown procedural family {family!r}; valid families are {sorted(LABEL_NAMES)}")
    return tuple(LABEL_NAMES[family])


def _parse_source(raw: Any, where: str, data_root: Path) -> dict[str, Any]:
    source = dict(_require_mapping(raw, f"{where}.source"))
    kind = source.get("kind")
    if kind not in SOURCE_KINDS:
        raise CatalogError(f"{where}.source.kind: {kind!r} is not one of {list(SOURCE_KINDS)}")
    _check_keys(source, _SOURCE_KEYS[kind], f"{where}.source")
    if kind == "procedural":
        family = source.get("family")
        if not isinstance(family, str):
            raise CatalogError(f"{where}.source.family: a family name is required")
        for key, default, minimum in (("count", None, 1), ("seed", 0, 0)):
            value = source.get(key, default)
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise CatalogError(f"{where}.source.{key}: expected an integer >= {minimum}, got {value!r}")
            source[key] = value
        return source
    if not isinstance(source.get("path"), str):
        raise CatalogError(f"{where}.source.path: a folder path (relative to the data root) is required")
    source["path"] = _inside(data_root / source["path"], data_root, f"{where}.source.path")
    source.setdefault("glob", "**/*")
    glob = source["glob"]
    if not isinstance(glob, str) or not glob or ".." in Path(glob).parts or Path(glob).is_absolute():
        raise CatalogError(f"{where}.source.glob: expected a relative glob inside the folder, got {glob!r}")
    if not isinstance(source.setdefault("allow_empty", False), bool):
        raise CatalogError(f"{where}.source.allow_empty: expected true or false, got {source['allow_empty']!r}")
    source.setdefault("labels", "auto")
    if source["labels"] not in LABEL_MODES:
        raise CatalogError(f"{where}.source.labels: {source['labels']!r} is not one of {list(LABEL_MODES)}")
    return source


def _layout_path(pattern: str, catalog: str, where: str) -> str:
    try:
        return pattern.format(catalog=catalog)
    except (KeyError, IndexError, ValueError) as exc:
        raise CatalogError(
            f"{where}: {pattern!r} is not a valid pattern ({type(exc).__name__}: {exc}); "
            "the one placeholder is {catalog}"
        ) from None


def load_catalog_file(catalog_file: str | Path, sections: Mapping[str, type] = NO_SECTIONS) -> dict[str, Catalog]:
    """Parse and validate a whole catalog file (every section by its config class). Returns {name: Catalog}."""
    catalog_file = Path(catalog_file)
    try:
        raw = catalog_file.read_bytes()
    except FileNotFoundError as exc:
        raise CatalogError(f"catalog file {catalog_file} does not exist") from exc
    except OSError as exc:
        raise CatalogError(f"catalog file {catalog_file} cannot be read: {exc}") from exc
    key = tuple(sorted(sections.items()))
    return dict(_parse(str(catalog_file), str(catalog_file.absolute()), raw, key))


@functools.lru_cache(maxsize=16)
def _parse(shown: str, absolute: str, raw: bytes, sections: tuple[tuple[str, type], ...]):
    """The parse of one file content at one place (cached: one parse per command however many stages ask)."""
    catalog_file = Path(shown)
    try:
        document = yaml.safe_load(raw.decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        raise CatalogError(f"catalog file {catalog_file} cannot be read: {exc}") from exc
    document = _require_mapping(document, str(catalog_file))
    _check_keys(document, _TOP_KEYS, str(catalog_file))

    data_root = (Path(absolute).parent / str(document.get("data_root", "data"))).resolve()
    if data_root == data_root.parent:
        raise CatalogError(f"{catalog_file}: data_root {data_root} is a file system's root; give it a folder")
    layout = dict(DEFAULT_LAYOUT)
    custom_layout = _require_mapping(document.get("layout", {}), f"{catalog_file}: layout")
    _check_keys(custom_layout, set(DEFAULT_LAYOUT), f"{catalog_file}: layout")
    layout.update({key: str(value) for key, value in custom_layout.items()})
    section_classes = dict(sections)

    entries = _require_mapping(document.get("catalogs"), f"{catalog_file}: catalogs")
    if not entries:
        raise CatalogError(f"{catalog_file}: no catalogs defined")
    catalogs = {}
    for name, raw_entry in entries.items():
        where = f"{catalog_file}: catalog {name!r}"
        if not isinstance(name, str) or _SAFE_ID.search(name):
            raise CatalogError(f"{where}: a name may hold only letters, digits, '_', '.' and '-'")
        entry = _require_mapping(raw_entry, where)
        _check_keys(entry, _ENTRY_KEYS | set(section_classes), where)
        if "source" not in entry:
            raise CatalogError(f"{where}: a 'source' is required")
        source = _parse_source(entry["source"], where, data_root)
        if source["kind"] == "procedural":
            default_names = _procedural_label_names(source["family"])
        else:
            default_names = ()
        label_names = entry.get("label_names", list(default_names))
        if not isinstance(label_names, list) or not all(isinstance(n, str) for n in label_names):
            raise CatalogError(f"{where}.label_names: expected a list of names")
        if len(set(label_names)) != len(label_names):
            raise CatalogError(f"{where}.label_names: names repeat: {label_names}")
        settings = {
            section: load_section(cls, entry.get(section), f"{where}.{section}")
            for section, cls in section_classes.items()
        }
        folders = {
            key: _inside(
                data_root / _layout_path(pattern, name, f"{catalog_file}: layout {key}"),
                data_root,
                f"{where} (layout {key})",
            )
            for key, pattern in layout.items()
        }
        catalogs[name] = Catalog(
            name=name,
            source=source,
            label_names=tuple(label_names),
            layout=CatalogLayout(**folders, root=data_root),
            settings=MappingProxyType(settings),
            description=str(entry.get("description", "")),
        )
    return tuple(catalogs.items())


def load_catalog(catalog_file: str | Path, name: str, sections: Mapping[str, type] = NO_SECTIONS) -> Catalog:
    """The catalog called `name`; CatalogError listing the defined names if there is none."""
    catalogs = load_catalog_file(catalog_file, sections)
    if name not in catalogs:
        raise CatalogError(f"{catalog_file}: no catalog named {name!r}; defined: {sorted(catalogs)}")
    return catalogs[name]
