"""Blob store: content addressed, atomic write (no temp files left), idempotent, keys validated."""

import numpy as np
import pytest

from app.store.blobs import BlobStore, sha256_hex


def test_put_get_is_content_addressed(tmp_path):
    store = BlobStore(tmp_path)
    key = store.put(b"hello")
    assert key == sha256_hex(b"hello")
    assert store.get(key) == b"hello"
    assert store.put(b"hello") == key  # idempotent
    assert not list(store.root.rglob(".tmp-*"))
    store.delete(key)
    assert not store.exists(key)


def test_arrays_roundtrip(tmp_path):
    store = BlobStore(tmp_path)
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    key = store.put_arrays(a=a, b=np.array([1, 2], dtype=np.int64))
    out = store.get_arrays(key)
    np.testing.assert_array_equal(out["a"], a)
    assert out["a"].dtype == np.float32


@pytest.mark.parametrize("key", ["../../etc/passwd", "ab", "Z" * 64])
def test_rejects_keys_that_are_not_hashes(tmp_path, key):
    with pytest.raises(ValueError, match="not a blob key"):
        BlobStore(tmp_path).path(key)
