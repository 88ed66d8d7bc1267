"""The on-disk layout of a deploy target and of the runtime's bundle store (the same layout)::

    <root>/releases/<bundle_version>/   verified bundles, one folder each
    <root>/current  -> releases/<v>     the active bundle (a relative symlink)
    <root>/previous -> releases/<u>     the one before, for rollback
    <root>/staging/                     uploads and copies in progress; emptied on start

A bundle reaches ``releases/`` only after :func:`dexknot.deploy.bundle.verify_bundle` passed on
the staged copy, and ``current`` is switched by renaming a new link over it (``rename(2)`` is
atomic), so a reader sees the old or the new bundle, never a mix. An interrupted copy stays
in ``staging/`` and is discarded by :meth:`ReleaseStore.discard_staging`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from dexknot.deploy.bundle import BundleError, verify_bundle

RELEASES, CURRENT, PREVIOUS, STAGING = "releases", "current", "previous", "staging"


class ReleaseStore:
    """A target folder ``root`` (created on first use)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @staticmethod
    def is_store(path: str | Path) -> bool:
        return (Path(path) / RELEASES).is_dir()

    def _link_target(self, name: str) -> Path | None:
        link = self.root / name
        if not link.is_symlink():
            return None
        target = (self.root / os.readlink(link)).resolve()
        return target if target.is_dir() else None

    @property
    def current(self) -> Path | None:
        """The active release folder, or None."""
        return self._link_target(CURRENT)

    @property
    def previous(self) -> Path | None:
        return self._link_target(PREVIOUS)

    def staging_dir(self) -> Path:
        """A fresh folder under ``staging/`` to copy or unpack a bundle into."""
        staging = self.root / STAGING
        staging.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix="incoming.", dir=staging))

    def discard_staging(self) -> list[str]:
        """Remove everything under ``staging/`` (interrupted uploads); returns what was removed."""
        staging = self.root / STAGING
        removed = sorted(p.name for p in staging.iterdir()) if staging.is_dir() else []
        for name in removed:
            path = staging / name
            shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
        return removed

    def _switch(self, name: str, release: Path) -> None:
        link = self.root / name
        tmp = self.root / f".{name}.{os.getpid()}.tmp"
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(os.path.relpath(release, self.root), tmp)
        os.replace(tmp, link)

    def add(self, staged: str | Path) -> Path:
        """Verify the staged bundle folder and move it to ``releases/<version>`` (not yet active)."""
        manifest = verify_bundle(staged)
        release = self.root / RELEASES / manifest["bundle_version"]
        release.parent.mkdir(parents=True, exist_ok=True)
        if release.is_dir():
            verify_bundle(release)
            shutil.rmtree(staged)
        else:
            os.replace(staged, release)
        return release

    def activate(self, release: str | Path) -> None:
        """Make ``release`` current; the current one (if another) becomes previous."""
        release = Path(release).resolve()
        if not release.is_dir() or release.parent != (self.root / RELEASES).resolve():
            raise BundleError(f"{release}: not a release of {self.root}")
        current = self.current
        if current is not None and current != release:
            self._switch(PREVIOUS, current)
        self._switch(CURRENT, release)

    def rollback(self) -> Path:
        """Swap current and previous; returns the new current release."""
        previous = self.previous
        if previous is None:
            raise BundleError(f"{self.root / PREVIOUS}: no previous release to roll back to")
        self.activate(previous)
        return previous

    def prune(self, keep: int) -> list[str]:
        """Delete all but the ``keep`` newest releases (never current or previous); returns the removed versions."""
        releases = self.root / RELEASES
        if not releases.is_dir():
            return []
        protected = {p for p in (self.current, self.previous) if p is not None}
        by_age = sorted((p for p in releases.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime, reverse=True)
        removed = []
        for path in by_age[keep:]:
            if path.resolve() not in protected:
                shutil.rmtree(path)
                removed.append(path.name)
        return removed
