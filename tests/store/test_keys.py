"""Finding a key to revoke: by key id, whole key or row id, whatever digits the key id happens to hold."""

from app.store import keys
from app.store.keys import ApiKeyRepository, KeyCheck


def test_an_all_digit_key_id_is_found_as_a_key_id_not_a_row_id(db_session, monkeypatch):
    # token_hex(4) is all decimal digits about once in 43 keys; pin one such id
    monkeypatch.setattr(keys.secrets, "token_hex", lambda n: "97242190" if n == 4 else "ab" * n)
    repo = ApiKeyRepository(db_session)
    row, plaintext = repo.create("mallory")
    assert row.key_id == "97242190"
    assert repo.find("97242190") is row
    assert repo.find(plaintext) is row
    assert repo.find(str(row.id)) is row  # the row id still works where no key id matches
    repo.revoke(row)
    assert repo.check(plaintext) is KeyCheck.REVOKED


def test_unknown_idents_find_nothing(db_session):
    repo = ApiKeyRepository(db_session)
    repo.create("alice")
    assert repo.find("deadbeef") is None
    assert repo.find("999999") is None
    assert repo.find("ssk_deadbeef_secret") is None
