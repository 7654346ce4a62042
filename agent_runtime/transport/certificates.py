"""Checking a bundle's certificates with the standard library, as every process does at its start.

Making a bundle needs ``cryptography`` (keys, signatures, extensions); checking one
does not.  Every agent checks its own certificate at its start, and ``cryptography``
maps about 8 MB into each process that imports it, where Python's ``ssl`` (the
system's OpenSSL, whose libcrypto ``hashlib`` has already loaded) adds about 1 MB
(BENCHMARKS.md, "RSS").  Two parts:

* :func:`read_certificate`: the few fields of a PEM certificate that a bundle
  check names in its messages (subject common names and organizational units,
  the end of its validity), read from its DER;
* :func:`check_pair`: a TLS handshake in memory, no socket, between the role's
  certificate and key (the client) and a server that requires a client
  certificate and trusts only the bundle's CA.  OpenSSL then checks what
  zenoh's mutual TLS will ask of the pair: the key belongs to the certificate,
  the CA signed it, it is within its validity period, and it may authenticate a
  client.
"""
from __future__ import annotations

import datetime as _dt
import ssl
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

# the attribute types of a subject that a bundle uses (X.520: id-at 3, 10, 11), as DER object identifiers
_COMMON_NAME = bytes.fromhex("550403")
_ORGANIZATION = bytes.fromhex("55040a")
_ORGANIZATIONAL_UNIT = bytes.fromhex("55040b")

_SEQUENCE, _SET, _OID, _UTC_TIME, _GENERALIZED_TIME, _VERSION = 0x30, 0x31, 0x06, 0x17, 0x18, 0xA0
_TEXT = {0x0C: "utf-8", 0x13: "ascii", 0x16: "ascii", 0x14: "latin-1", 0x1E: "utf-16-be"}  # string types


@dataclass(frozen=True)
class CertificateFields:
    """What a bundle check reads of a certificate: its subject's names and the end of its validity."""

    common_names: tuple[str, ...]
    organizations: tuple[str, ...]
    organizational_units: tuple[str, ...]
    not_after: _dt.datetime  # UTC


def _element(der: bytes, at: int, end: int) -> tuple[int, int, int]:
    """(tag, start, end) of the content of the DER element at ``at``, which must end by ``end``."""
    if at + 2 > end:
        raise ValueError(f"DER element at byte {at} is truncated")
    tag, first, at = der[at], der[at + 1], at + 2
    if first < 0x80:
        length = first
    else:
        size = first & 0x7F
        if not 1 <= size <= 4 or at + size > end:
            raise ValueError(f"DER length at byte {at - 1} is malformed")
        length, at = int.from_bytes(der[at:at + size], "big"), at + size
    if at + length > end:
        raise ValueError(f"DER element at byte {at} runs past its container")
    return tag, at, at + length


def _children(der: bytes, start: int, end: int) -> list[tuple[int, int, int]]:
    out, at = [], start
    while at < end:
        out.append(_element(der, at, end))
        at = out[-1][2]
    return out


def _expect(element: tuple[int, int, int], tag: int, what: str) -> tuple[int, int, int]:
    if element[0] != tag:
        raise ValueError(f"{what}: expected DER tag {tag:#04x}, found {element[0]:#04x}")
    return element


def _time(der: bytes, element: tuple[int, int, int]) -> _dt.datetime:
    tag, start, end = element
    text = der[start:end].decode("ascii")
    if tag == _UTC_TIME:  # YYMMDDHHMMSSZ, years 1950-2049 (RFC 5280, 4.1.2.5.1)
        year = int(text[:2])
        text = f"{1900 + year if year >= 50 else 2000 + year}{text[2:]}"
    elif tag != _GENERALIZED_TIME:
        raise ValueError(f"validity: expected a UTCTime or GeneralizedTime, found DER tag {tag:#04x}")
    return _dt.datetime.strptime(text, "%Y%m%d%H%M%SZ").replace(tzinfo=_dt.UTC)


def _name(der: bytes, element: tuple[int, int, int]) -> dict[bytes, list[str]]:
    """A Name (a sequence of sets of type-value pairs) as type -> values, in order."""
    values: dict[bytes, list[str]] = {}
    for rdn in _children(der, element[1], element[2]):
        for pair in _children(der, *_expect(rdn, _SET, "name")[1:]):
            kind, value = _children(der, *_expect(pair, _SEQUENCE, "name attribute")[1:])
            tag, start, end = value
            if tag not in _TEXT:
                continue  # not a string type: a bundle's subjects hold none of these
            values.setdefault(der[slice(*_expect(kind, _OID, "attribute type")[1:])], []).append(
                der[start:end].decode(_TEXT[tag]))
    return values


def parse_certificate(der: bytes) -> CertificateFields:
    """The fields of a DER certificate (RFC 5280, 4.1); ValueError if it is not one."""
    try:
        tag, start, end = _element(der, 0, len(der))
        if tag != _SEQUENCE or end != len(der):
            raise ValueError("a certificate is one DER sequence")
        tbs = _expect(_children(der, start, end)[0], _SEQUENCE, "tbsCertificate")
        fields = _children(der, tbs[1], tbs[2])
        if fields and fields[0][0] == _VERSION:
            fields = fields[1:]
        # serial number, signature algorithm, issuer, validity, subject
        validity = _children(der, *_expect(fields[3], _SEQUENCE, "validity")[1:])
        subject = _name(der, _expect(fields[4], _SEQUENCE, "subject"))
        not_after = _time(der, validity[1])
    except (IndexError, UnicodeDecodeError) as exc:
        raise ValueError(f"not an X.509 certificate ({type(exc).__name__})") from None
    return CertificateFields(tuple(subject.get(_COMMON_NAME, ())), tuple(subject.get(_ORGANIZATION, ())),
                             tuple(subject.get(_ORGANIZATIONAL_UNIT, ())), not_after)


def read_certificate(path: Path) -> CertificateFields:
    """The fields of the PEM certificate in ``path``; ValueError if it holds none, OSError if unreadable."""
    text = Path(path).read_text(encoding="ascii", errors="replace").strip()
    try:
        der = ssl.PEM_cert_to_DER_cert(text)
    except ValueError:
        raise ValueError("not a PEM certificate") from None
    return parse_certificate(der)


class PairProblem(Enum):
    """What a certificate and key fail (``check_pair``)."""

    KEY_UNREADABLE = "key unreadable"
    KEY_MISMATCH = "key mismatch"
    NOT_TRUSTED = "not trusted"
    EXPIRED = "expired"  # the certificate or its CA is past its notAfter (the bundle says which, with the date)
    CA_UNREADABLE = "CA unreadable"


#: OpenSSL's X509_V_ERR_CERT_HAS_EXPIRED: an expiry is told by this code, not by its words (which may change)
_CERT_HAS_EXPIRED = 10


def _no_password() -> bytes:
    # an encrypted key must fail, not make OpenSSL prompt on the terminal (a process that hangs)
    raise ValueError("the key is encrypted")


def check_pair(cert: Path, key: Path, ca: Path) -> tuple[PairProblem, str] | None:
    """None if ``key`` is the key of ``cert`` and ``ca`` vouches for it as a client; else what fails, and
    OpenSSL's own words for it (``certificate has expired``, ``unable to get local issuer certificate``...)."""
    client = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    client.check_hostname = False
    client.verify_mode = ssl.CERT_NONE  # the server's side is not what is checked
    try:
        client.load_cert_chain(cert, key, password=_no_password)
    except ssl.SSLError as exc:
        if exc.reason == "KEY_VALUES_MISMATCH":
            return PairProblem.KEY_MISMATCH, "the key is not the certificate's"
        return PairProblem.KEY_UNREADABLE, str(exc.reason or exc)
    except ValueError as exc:
        return PairProblem.KEY_UNREADABLE, str(exc)
    server = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server.load_cert_chain(cert, key, password=_no_password)  # a server needs one: the same, just checked
    server.verify_mode = ssl.CERT_REQUIRED
    try:
        server.load_verify_locations(cafile=str(ca))
    except ssl.SSLError as exc:
        return PairProblem.CA_UNREADABLE, str(exc.reason or exc)
    to_server, to_client = ssl.MemoryBIO(), ssl.MemoryBIO()
    ours = client.wrap_bio(to_client, to_server, server_side=False)
    theirs = server.wrap_bio(to_server, to_client, server_side=True)
    client_done = server_done = False
    for _ in range(8):  # TLS 1.3: the client's hello, the server's flight, the client's certificate
        for end, done in ((ours, client_done), (theirs, server_done)):
            if done:
                continue
            try:
                end.do_handshake()
            except ssl.SSLWantReadError:
                continue
            except ssl.SSLCertVerificationError as exc:
                kind = PairProblem.EXPIRED if exc.verify_code == _CERT_HAS_EXPIRED else PairProblem.NOT_TRUSTED
                return kind, exc.verify_message or str(exc)
            except ssl.SSLError as exc:
                if end is theirs:
                    return PairProblem.NOT_TRUSTED, str(exc.reason or exc)
                raise  # the client's side failing is not about the certificate: a defect here
            if end is ours:
                client_done = True
            else:
                server_done = True
        if server_done:
            return None
    raise RuntimeError("a TLS handshake in memory did not finish in 8 rounds")
