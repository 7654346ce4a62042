"""The bundle check on the standard library (transport/certificates.py), against cryptography's own reading.

Certificates are made here with cryptography (an independent implementation): the
DER reader must agree with it field by field, and the in-memory handshake must
refuse each kind of bad pair with OpenSSL's words for it.
"""
from __future__ import annotations

import datetime as dt
import os
import shutil
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agent_runtime.transport.certificates import PairProblem, check_pair, parse_certificate, read_certificate
from agent_runtime.transport.security import SecurityError, create_bundle, load_bundle

RUN = "cert-test"
NOW = dt.datetime.now(dt.UTC)


def _name(cn: str, ou: str = RUN) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "consensus run"),
                      x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, ou)])


def _cert(cn: str, key, issuer: x509.Name, issuer_key, *, start: dt.datetime, end: dt.datetime, ca: bool = False,
          usages=(ExtendedKeyUsageOID.CLIENT_AUTH,)) -> x509.Certificate:
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(issuer).public_key(key.public_key())
         .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
         .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True))
    if not ca:
        b = b.add_extension(x509.ExtendedKeyUsage(list(usages)), critical=False)
    return b.sign(issuer_key, hashes.SHA256())


class OwnCA:
    """A CA of the test's own (a bundle never writes its CA's key), issuing leaves on demand."""

    def __init__(self, folder: Path, *, start: dt.timedelta = dt.timedelta(days=-1),
                 end: dt.timedelta = dt.timedelta(days=30)) -> None:
        self.folder = folder
        self.key = ec.generate_private_key(ec.SECP256R1())
        self.name = _name("consensus CA")
        self.cert = _cert("consensus CA", self.key, self.name, self.key, start=NOW + start, end=NOW + end, ca=True)
        self.path = self._write("ca.pem", self.cert.public_bytes(serialization.Encoding.PEM))

    def _write(self, name: str, data: bytes, mode: int = 0o644) -> Path:
        path = self.folder / name
        path.write_bytes(data)
        os.chmod(path, mode)
        return path

    def leaf(self, cn: str, *, start: dt.timedelta = dt.timedelta(days=-1), end: dt.timedelta = dt.timedelta(days=30),
             usages=(ExtendedKeyUsageOID.CLIENT_AUTH,), encrypted: bool = False) -> tuple[Path, Path]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(cn, key, self.name, self.key, start=NOW + start, end=NOW + end, usages=usages)
        enc = serialization.BestAvailableEncryption(b"secret") if encrypted else serialization.NoEncryption()
        key_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, enc)
        return (self._write(f"{cn}.pem", cert.public_bytes(serialization.Encoding.PEM)),
                self._write(f"{cn}.key", key_pem, 0o600))


@pytest.fixture
def ca(tmp_path) -> OwnCA:
    return OwnCA(tmp_path)


def test_the_reader_agrees_with_cryptography_on_every_certificate_of_a_bundle(tmp_path):
    bundle = create_bundle(tmp_path / "b", RUN, {1: [2], 2: [1]})
    for path in [bundle.ca, *(bundle.cert(r) for r in bundle.roles)]:
        theirs = x509.load_pem_x509_certificate(path.read_bytes())
        ours = read_certificate(path)

        def values(oid, cert=theirs):
            return tuple(a.value for a in cert.subject.get_attributes_for_oid(oid))
        assert ours.common_names == values(NameOID.COMMON_NAME), path
        assert ours.organizations == values(NameOID.ORGANIZATION_NAME), path
        assert ours.organizational_units == values(NameOID.ORGANIZATIONAL_UNIT_NAME) == (RUN,), path
        assert ours.not_after == theirs.not_valid_after_utc, path


@pytest.mark.parametrize("years", [1, 30, 80])  # RFC 5280: UTCTime up to 2049, GeneralizedTime from 2050
def test_the_reader_reads_both_kinds_of_time(ca, years):
    cert_path, _ = ca.leaf("agent-1", end=dt.timedelta(days=365 * years))
    theirs = x509.load_pem_x509_certificate(cert_path.read_bytes())
    assert read_certificate(cert_path).not_after == theirs.not_valid_after_utc


def test_a_truncated_or_damaged_certificate_is_a_value_error_never_another_exception(ca):
    import ssl

    der = ssl.PEM_cert_to_DER_cert(ca.leaf("agent-1")[0].read_text())
    parse_certificate(der)
    for cut in range(len(der)):
        with pytest.raises(ValueError):
            parse_certificate(der[:cut])
    damaged = 0
    for at in range(0, len(der), 3):  # a flipped length or tag byte either still reads or is refused
        try:
            parse_certificate(der[:at] + bytes([der[at] ^ 0xFF]) + der[at + 1:])
        except ValueError:
            damaged += 1
    assert damaged > 0


def test_a_good_pair_passes_the_handshake(ca):
    assert check_pair(*ca.leaf("agent-1"), ca.path) is None
    both = (ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH)
    assert check_pair(*ca.leaf("agent-2", usages=both), ca.path) is None


@pytest.mark.parametrize("kind, leaf, problem, words", [
    ("expired", dict(start=dt.timedelta(days=-10), end=dt.timedelta(days=-1)), PairProblem.EXPIRED,
     "certificate has expired"),
    ("not yet valid", dict(start=dt.timedelta(days=1), end=dt.timedelta(days=10)), PairProblem.NOT_TRUSTED,
     "certificate is not yet valid"),
    ("a server's only", dict(usages=(ExtendedKeyUsageOID.SERVER_AUTH,)), PairProblem.NOT_TRUSTED,
     "unsuitable certificate purpose"),
])
def test_the_handshake_refuses_a_certificate_of_the_ca_it_may_not_use(ca, kind, leaf, problem, words):
    assert check_pair(*ca.leaf("agent-1", **leaf), ca.path) == (problem, words), kind


def test_the_handshake_names_a_foreign_ca_a_wrong_key_and_an_unreadable_key(ca, tmp_path):
    (tmp_path / "other").mkdir()
    other = OwnCA(tmp_path / "other")
    cert, key = other.leaf("agent-1")
    # the same subject name as ours: OpenSSL takes our CA for its issuer, and the signature fails
    assert check_pair(cert, key, ca.path) == (PairProblem.NOT_TRUSTED, "certificate signature failure")
    mine, _ = ca.leaf("agent-2")
    assert check_pair(mine, key, ca.path)[0] is PairProblem.KEY_MISMATCH
    encrypted = ca.leaf("agent-3", encrypted=True)
    assert check_pair(*encrypted, ca.path) == (PairProblem.KEY_UNREADABLE, "the key is encrypted")  # no prompt
    junk = tmp_path / "junk.key"
    junk.write_text("not a key")
    assert check_pair(mine, junk, ca.path)[0] is PairProblem.KEY_UNREADABLE
    assert check_pair(mine, key, junk)[0] is PairProblem.KEY_MISMATCH  # the pair is checked before the CA
    good_cert, good_key = ca.leaf("agent-4")
    assert check_pair(good_cert, good_key, junk)[0] is PairProblem.CA_UNREADABLE


def _bundle_signed_by(ca: OwnCA, tmp_path: Path, name: str, **leaf) -> Path:
    """A bundle whose CA is ``ca`` and whose agent-1 has a leaf of it (the other roles keep theirs)."""
    bundle = create_bundle(tmp_path / f"{name}-made", RUN, {1: [2], 2: [1]})
    d = tmp_path / name
    shutil.copytree(bundle.directory, d)
    os.chmod(d, 0o700)
    cert, key = ca.leaf("agent-1", **leaf)
    shutil.copy(ca.path, d / "ca.pem")
    shutil.copy(cert, d / "agent-1.pem")
    shutil.copy(key, d / "agent-1.key")
    os.chmod(d / "agent-1.key", stat.S_IRUSR | stat.S_IWUSR)
    return d


def test_a_bundle_whose_ca_expired_says_so_once_with_its_date(tmp_path):
    """The CA itself expired (its leaf still valid): one line naming the CA and its date, no second line
    from the handshake (OpenSSL's "certificate has expired" for the chain), and a way out."""
    (tmp_path / "ca").mkdir()
    old_ca = OwnCA(tmp_path / "ca", start=dt.timedelta(days=-20), end=dt.timedelta(days=-3))
    d = _bundle_signed_by(old_ca, tmp_path, "old-ca", start=dt.timedelta(days=-10), end=dt.timedelta(days=30))
    assert check_pair(d / "agent-1.pem", d / "agent-1.key", d / "ca.pem")[0] is PairProblem.EXPIRED
    with pytest.raises(SecurityError) as e:
        load_bundle(d, roles=["agent-1"])
    lines = [line for line in str(e.value).splitlines() if line.strip().startswith("- ")]
    day = f"{NOW - dt.timedelta(days=3):%Y-%m-%d}"
    assert lines == [f"  - {d / 'ca.pem'} (the bundle's CA) expired on {day}: no certificate it issued is trusted "
                     "any more; make a new bundle (consensus secure init)"], lines


def test_a_bundle_with_an_expired_certificate_says_so_once_with_its_date(ca, tmp_path):
    """An agent's certificate of its CA, expired: one line with the date, not a second from the handshake."""
    d = _bundle_signed_by(ca, tmp_path, "expired", start=dt.timedelta(days=-10), end=dt.timedelta(days=-2))
    with pytest.raises(SecurityError) as e:
        load_bundle(d, roles=["agent-1"])
    lines = [line for line in str(e.value).splitlines() if line.strip().startswith("- ")]
    day = f"{NOW - dt.timedelta(days=2):%Y-%m-%d}"
    assert lines == [f"  - agent-1: {d / 'agent-1.pem'} expired on {day}"], lines
    # the same CA, a valid certificate: the bundle opens for that role
    cert, key = ca.leaf("agent-1")
    shutil.copy(cert, d / "agent-1.pem")
    shutil.copy(key, d / "agent-1.key")
    assert load_bundle(d, roles=["agent-1"]).run_id == RUN


def test_an_agent_checks_its_bundle_without_loading_cryptography(tmp_path):
    """What the agent process imports to check its own files: ssl, not cryptography (8 MB of its RSS)."""
    import subprocess
    import sys

    bundle = create_bundle(tmp_path / "b", RUN, {1: [2], 2: [1]})
    probe = ("import sys\n"
             "import agent_runtime.agent.main\n"
             "from agent_runtime.agent.link import own_bundle\n"
             f"assert own_bundle({str(bundle.directory)!r}, 2).run_id == {RUN!r}\n"
             "print(sorted(m for m in sys.modules if m.split('.')[0] in ('cryptography', 'ssl')))\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["['ssl']"], out.stdout
