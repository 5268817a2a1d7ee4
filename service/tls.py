"""TLS material for the servers and the clients: PEM files checked once, before anything listens.

A server's certificate and key are checked at start (readable, PEM, a certificate and a private key
that belong together, no passphrase) so a bad file is refused in one line instead of failing the
first handshake. The same bytes then go to both transports: gRPC takes PEM bytes
(``grpc.ssl_server_credentials``), uvicorn takes the file paths. Clients take a CA bundle (and, for
mutual TLS, their own certificate and key) as a file path or as PEM bytes.

Only the standard library is used here (``ssl`` parses the PEM); gRPC credentials are built from the
bytes by the modules that own the channels and servers.
"""
from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path

PemSource = str | Path | bytes


class TLSConfigError(ValueError):
    """A TLS file or combination of TLS settings that cannot be used; the message is one line."""


def _where(path: Path, label: str, flag: str | None) -> str:
    return f"{label} {path}" + (f" ({flag})" if flag else "")


def read_pem(source: PemSource, label: str, flag: str | None = None) -> bytes:
    """The bytes of a PEM file (or PEM bytes given directly); refused unless they hold a PEM block."""
    if isinstance(source, (bytes, bytearray)):
        data, where = bytes(source), label
    else:
        path = Path(source)
        where = _where(path, label, flag)
        try:
            data = path.read_bytes()
        except IsADirectoryError:
            raise TLSConfigError(f"{where}: is a directory, not a PEM file") from None
        except FileNotFoundError:
            raise TLSConfigError(f"{where}: file not found") from None
        except PermissionError:
            raise TLSConfigError(f"{where}: not readable (permission denied)") from None
        except OSError as exc:
            raise TLSConfigError(f"{where}: cannot read ({exc.strerror})") from None
    if b"-----BEGIN " not in data:
        raise TLSConfigError(f"{where}: not a PEM file (no '-----BEGIN ...-----' block)")
    return data


def _check_certificates(data: bytes, where: str) -> None:
    if b"-----BEGIN CERTIFICATE-----" not in data:
        raise TLSConfigError(f"{where}: holds no PEM certificate ('-----BEGIN CERTIFICATE-----')")
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_verify_locations(cadata=data.decode("ascii", "replace"))
    except ssl.SSLError as exc:
        raise TLSConfigError(f"{where}: not a valid PEM certificate ({exc.reason or exc})") from None


@dataclass(frozen=True)
class ServerTLS:
    """Checked server material: PEM bytes for gRPC, paths for uvicorn."""

    cert_file: Path
    key_file: Path
    client_ca_file: Path | None
    cert_pem: bytes
    key_pem: bytes
    client_ca_pem: bytes | None

    @property
    def mutual(self) -> bool:
        """Client certificates are required (signed by ``client_ca``)."""
        return self.client_ca_pem is not None


def load_server_tls(cert: Path | None, key: Path | None, client_ca: Path | None) -> ServerTLS | None:
    """The checked TLS material of ``serve``; None when TLS is off. Raises :class:`TLSConfigError`."""
    if cert is None and key is None:
        if client_ca is not None:
            raise TLSConfigError("--tls-client-ca (VPRLOC_TLS_CLIENT_CA) needs --tls-cert and --tls-key: "
                                 "client certificates are checked only over TLS")
        return None
    if cert is None or key is None:
        missing = "--tls-cert (VPRLOC_TLS_CERT)" if cert is None else "--tls-key (VPRLOC_TLS_KEY)"
        raise TLSConfigError(f"TLS needs both a certificate and its key: {missing} is missing")
    cert, key = Path(cert), Path(key)
    cert_pem = read_pem(cert, "TLS certificate", "--tls-cert")
    _check_certificates(cert_pem, _where(cert, "TLS certificate", "--tls-cert"))
    key_pem = read_pem(key, "TLS key", "--tls-key")
    if b"PRIVATE KEY-----" not in key_pem:
        raise TLSConfigError(f"{_where(key, 'TLS key', '--tls-key')}: holds no PEM private key "
                             "('-----BEGIN ... PRIVATE KEY-----')")
    _check_pair(cert, key)
    ca_pem = None
    if client_ca is not None:
        client_ca = Path(client_ca)
        ca_pem = read_pem(client_ca, "client CA", "--tls-client-ca")
        _check_certificates(ca_pem, _where(client_ca, "client CA", "--tls-client-ca"))
    return ServerTLS(cert, key, client_ca, cert_pem, key_pem, ca_pem)


def _check_pair(cert: Path, key: Path) -> None:
    """The key is unencrypted and belongs to the certificate (OpenSSL compares the public keys)."""
    asked = []

    def no_passphrase() -> bytes:  # without it OpenSSL would prompt on the terminal
        asked.append(True)
        return b""

    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(cert, key, password=no_passphrase)
    except ssl.SSLError as exc:
        where = f"TLS key {key} (--tls-key)"
        if asked:
            raise TLSConfigError(f"{where}: is passphrase-protected; give an unencrypted key") from None
        if "KEY_VALUES_MISMATCH" in str(exc):
            raise TLSConfigError(f"{where}: does not match the certificate {cert} (--tls-cert)") from None
        raise TLSConfigError(f"{where}: not a usable private key for {cert} ({exc.reason or exc})") from None


@dataclass(frozen=True)
class ClientTLS:
    """What a client trusts (``ca_pem``; None: the system's roots) and, for mutual TLS, who it is."""

    ca_pem: bytes | None = None
    cert_pem: bytes | None = None
    key_pem: bytes | None = None
    cert_file: Path | None = None  # set when the certificate and key were given as files
    key_file: Path | None = None

    def ssl_context(self) -> ssl.SSLContext:
        """A verifying client context (hostname checked) for the HTTP client: with a CA, only that CA
        is trusted; without one, the system's roots."""
        ctx = ssl.create_default_context(cadata=self.ca_pem.decode("ascii")) if self.ca_pem \
            else ssl.create_default_context()
        if self.cert_pem is not None:
            assert self.key_pem is not None  # load_client_tls never gives a certificate without its key
            _load_chain(ctx, self.cert_pem, self.key_pem, self.cert_file, self.key_file)
        return ctx


def load_client_tls(ca: PemSource | None = None, cert: PemSource | None = None,
                    key: PemSource | None = None) -> ClientTLS | None:
    """A client's TLS material; None when none is given (plaintext). Raises :class:`TLSConfigError`."""
    if ca is None and cert is None and key is None:
        return None
    if (cert is None) != (key is None):
        missing = "the client certificate (--tls-client-cert)" if cert is None else "its key (--tls-client-key)"
        raise TLSConfigError(f"a client certificate needs its key: {missing} is missing")
    ca_pem = None
    if ca is not None:
        ca_pem = read_pem(ca, "TLS CA", "--tls-ca")
        _check_certificates(ca_pem, "TLS CA" if isinstance(ca, bytes) else _where(Path(ca), "TLS CA", "--tls-ca"))
    cert_pem = key_pem = cert_file = key_file = None
    if cert is not None and key is not None:
        cert_pem = read_pem(cert, "client certificate", "--tls-client-cert")
        key_pem = read_pem(key, "client key", "--tls-client-key")
        if not isinstance(cert, (bytes, bytearray)) and not isinstance(key, (bytes, bytearray)):
            cert_file, key_file = Path(cert), Path(key)
        _load_chain(ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT), cert_pem, key_pem, cert_file, key_file)
    return ClientTLS(ca_pem, cert_pem, key_pem, cert_file, key_file)


def _load_chain(ctx: ssl.SSLContext, cert_pem: bytes, key_pem: bytes, cert_file: Path | None,
                key_file: Path | None) -> None:
    """Load a client certificate and key into ``ctx`` (checking they belong together). ``load_cert_chain``
    reads files only: PEM given as bytes goes through a private (0600) temporary file, removed at once."""
    import os
    import tempfile

    asked = []

    def no_passphrase() -> bytes:
        asked.append(True)
        return b""

    name = None
    try:
        if cert_file is None:
            fd, name = tempfile.mkstemp(prefix="vprloc-tls-", suffix=".pem")
            with os.fdopen(fd, "wb") as f:
                f.write(cert_pem.rstrip() + b"\n" + key_pem)
            ctx.load_cert_chain(name, password=no_passphrase)
        else:
            ctx.load_cert_chain(cert_file, key_file, password=no_passphrase)
    except ssl.SSLError as exc:
        if asked:
            raise TLSConfigError("the client key (--tls-client-key) is passphrase-protected; "
                                 "give an unencrypted key") from None
        if "KEY_VALUES_MISMATCH" in str(exc):
            raise TLSConfigError("the client key (--tls-client-key) does not match the client certificate "
                                 "(--tls-client-cert)") from None
        raise TLSConfigError(f"the client certificate and key are not usable ({exc.reason or exc})") from None
    finally:
        if name is not None:
            os.unlink(name)
