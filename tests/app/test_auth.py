"""API keys and rate limits alone (app.auth): the key file, the key's hash compared, scopes,
the token buckets on a fake clock."""

from __future__ import annotations

import hashlib

import pytest

from app.auth import (
    ANONYMOUS,
    OTHER,
    AuthError,
    KeyFileError,
    KeyStore,
    RateLimiter,
    key_digest,
    metric_name,
    parse_key_file,
    presented_key,
)


def _line(name: str, scopes: str, key: str) -> str:
    return f"{name} {scopes} {key_digest(key)}"


def test_key_digest_is_the_sha256_hex_of_the_key() -> None:
    assert key_digest("test") == hashlib.sha256(b"test").hexdigest() == (
        "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08")


def test_a_key_file_with_comments_and_blank_lines() -> None:
    text = ("# robots\n\n" + _line("robots", "predict", "k1") + "  # fleet A\n"
            + f"ops read,admin {key_digest('k2').upper()}\n")
    keys = parse_key_file(text)
    assert [(k.name, sorted(k.scopes)) for k in keys] == [("robots", ["predict"]),
                                                         ("ops", ["admin", "read"])]
    assert keys[1].digest == hashlib.sha256(b"k2").digest()  # upper-case hex accepted


@pytest.mark.parametrize("line, why", [
    ("robots predict", "expected '<name> <scopes> <sha256 hex>', got 2 fields"),
    ("robots predict,write " + "0" * 64, "scopes 'predict,write'"),
    ("robots predict secret-key-itself", "sha256 as 64 hex digits"),
    ("anonymous predict " + "0" * 64, "name 'anonymous'"),
    ("a/b predict " + "0" * 64, "name 'a/b'"),
])
def test_a_bad_line_is_refused_naming_the_file_and_line(line: str, why: str) -> None:
    with pytest.raises(KeyFileError) as e:
        parse_key_file("# header\n" + line + "\n", "keys.txt")
    assert str(e.value).startswith("keys.txt, line 2: ") and why in str(e.value)


def test_a_repeated_name_is_refused() -> None:
    with pytest.raises(KeyFileError, match="line 2: name 'a' appears twice"):
        parse_key_file(_line("a", "read", "x") + "\n" + _line("a", "predict", "y"))


@pytest.mark.parametrize("auth, x_key, want", [
    ("Bearer abc", None, "abc"), ("bearer  abc ", None, "abc"), (None, "xyz", "xyz"),
    ("Basic dXNlcg==", "xyz", "xyz"), ("Bearer ", None, None), (None, " ", None),
    (None, None, None),
])
def test_the_key_a_request_carries(auth, x_key, want) -> None:
    assert presented_key(auth, x_key) == want


def test_scopes_401_and_403(tmp_path) -> None:
    f = tmp_path / "keys"
    f.write_text(_line("robots", "predict", "k-robots") + "\n" + _line("ops", "read,admin",
                                                                       "k-ops") + "\n")
    store = KeyStore(f)
    assert store.authorize("k-robots", "predict") == "robots"
    assert store.authorize("k-ops", "admin") == "ops"
    with pytest.raises(AuthError) as e:
        store.authorize(None, "predict")
    assert e.value.status == 401 and "Authorization: Bearer" in e.value.message
    with pytest.raises(AuthError) as e:
        store.authorize("k-robot", "predict")
    assert (e.value.status, e.value.message, e.value.name) == (401, "unknown API key", None)
    with pytest.raises(AuthError) as e:
        store.authorize("k-robots", "admin")
    assert e.value.status == 403 and e.value.name == "robots"
    assert "k-robots" not in e.value.message  # the key itself is never echoed
    assert KeyStore(None).authorize(None, "admin") == ANONYMOUS  # no key file: open


def test_reload_takes_new_keys_and_a_bad_file_keeps_the_old_ones(tmp_path) -> None:
    f = tmp_path / "keys"
    f.write_text(_line("a", "predict", "old") + "\n")
    store = KeyStore(f)
    f.write_text(_line("a", "predict", "new") + "\n")
    assert store.reload() == 1
    assert store.identify("new").name == "a" and store.identify("old") is None
    f.write_text("a predict nothex\n")
    with pytest.raises(KeyFileError):
        store.reload()
    assert store.identify("new").name == "a"  # still in force
    f.unlink()
    with pytest.raises(KeyFileError, match="cannot read the key file"):
        store.reload()


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_request_bucket_holds_one_second_and_refills() -> None:
    clock = _Clock()
    lim = RateLimiter(requests_per_s=2.0, clock=clock)
    assert [lim.take_request("a") for _ in range(2)] == [0.0, 0.0]
    assert lim.take_request("a") == pytest.approx(0.5)  # one token comes in 0.5 s
    assert lim.take_request("b") == 0.0  # a bucket per caller
    clock.t += 0.5
    assert lim.take_request("a") == 0.0
    assert lim.take_agents("a", 10**6) == 0.0  # no agent limit set


def test_agent_bucket_lets_the_largest_request_through_once() -> None:
    clock = _Clock()
    lim = RateLimiter(agents_per_s=100.0, min_agent_burst=1000, clock=clock)
    assert lim.take_agents("a", 1000) == 0.0
    assert lim.take_agents("a", 50) == pytest.approx(0.5)
    clock.t += 10.0  # refilled to the burst, not beyond
    assert lim.take_agents("a", 1000) == 0.0
    assert lim.take_agents("a", 1) > 0
    assert lim.take_request("a") == 0.0  # no request limit set


@pytest.mark.parametrize("spec, want", [("", (0.0, 0.0)), ("5", (5.0, 0.0)),
                                        ("5, 2000", (5.0, 2000.0)), ("0,10", (0.0, 10.0))])
def test_rate_limit_spec(spec, want) -> None:
    lim = RateLimiter.parse(spec)
    assert (lim.requests_per_s, lim.agents_per_s) == want
    assert lim.enabled == any(want)


@pytest.mark.parametrize("spec", ["fast", "1,2,3", "-1", "nan", "5,"])
def test_a_bad_rate_limit_spec_is_refused(spec) -> None:
    with pytest.raises(ValueError, match="SSP_RATE_LIMIT"):
        RateLimiter.parse(spec)


def test_metric_labels_are_bounded() -> None:
    assert metric_name("robots", ["robots"]) == "robots"
    assert metric_name(ANONYMOUS, []) == ANONYMOUS
    assert metric_name("gone", ["robots"]) == OTHER


def test_a_changed_file_is_picked_up_within_the_check_interval(tmp_path) -> None:
    """A Secret volume updated in place: no signal, no reload call."""
    f = tmp_path / "keys"
    f.write_text(_line("a", "read", "old") + "\n")
    store = KeyStore(f, check_every_s=0.0)
    assert store.authorize("old", "read") == "a"
    f.write_text(_line("b", "read", "new-key") + "\n")  # another size: a new stamp
    assert store.authorize("new-key", "read") == "b"
    with pytest.raises(AuthError):
        store.authorize("old", "read")
    f.write_text("garbage\n")
    assert store.authorize("new-key", "read") == "b"  # a bad file: the old keys stay
    f.write_text(_line("c", "read", "c-key") + "\n")
    lazy = KeyStore(f, check_every_s=3600.0)
    f.write_text(_line("d", "read", "d-key-longer") + "\n")
    assert lazy.authorize("c-key", "read") == "c"  # not looked at again within the hour
