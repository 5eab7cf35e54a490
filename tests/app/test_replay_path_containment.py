"""A replay path stays inside the data directory: a link that leads to a sibling directory is
refused even when the sibling's name begins with the data directory's (``runs`` and
``runs-private``, ``runs2``): containment is by path components, never by a string prefix. The
same rule keeps such files out of the listing."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.routes.replay import list_recordings, resolve_data_path


@pytest.mark.parametrize("sibling", ["runs-private", "runs2", "runs.old"])
def test_a_link_to_a_sibling_with_a_longer_name_is_refused(tmp_path: Path, sibling: str) -> None:
    data = tmp_path / "runs"
    data.mkdir()
    (data / "own.parquet").write_bytes(b"x")
    private = tmp_path / sibling
    private.mkdir()
    (private / "secret.parquet").write_bytes(b"s")
    (data / "peek").symlink_to(private, target_is_directory=True)
    (data / "peek.parquet").symlink_to(private / "secret.parquet")
    assert resolve_data_path(data, "own.parquet") == (data / "own.parquet").resolve()
    for path in ("peek/secret.parquet", "peek.parquet"):
        with pytest.raises(ValueError, match=r"^path: must stay inside the data directory"):
            resolve_data_path(data, path)
    assert [f["path"] for f in list_recordings(data)] == ["own.parquet"]


def test_a_link_that_stays_inside_is_followed(tmp_path: Path) -> None:
    data = tmp_path / "runs"
    (data / "a").mkdir(parents=True)
    (data / "a" / "t.parquet").write_bytes(b"x")
    (data / "b").symlink_to(data / "a", target_is_directory=True)
    assert resolve_data_path(data, "b/t.parquet") == (data / "a" / "t.parquet").resolve()
