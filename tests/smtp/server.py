#!/usr/bin/env python3
"""A loopback SMTP server for damwatch's delivery tests (started by tests/smtp_support/mod.rs).

It listens on 127.0.0.1 on a free port and prints `READY <port>` on stdout once it accepts
connections. Every accepted message is written to OUT/NNNN.eml (the raw bytes as received)
with OUT/NNNN.json beside it (envelope sender and recipients, whether the session was
encrypted, who authenticated). Both files exist before the server answers 250, so a client
that got its 250 can read them at once.

Modes: `plain` (no TLS), `starttls` (STARTTLS offered and required), `tls` (implicit TLS from
the first byte). For the TLS modes a throwaway CA and a certificate for 127.0.0.1/localhost are
generated with trustme; the CA is written to OUT/ca.pem, and an unrelated CA to
OUT/other-ca.pem (a client trusting only that one must refuse the server).

`--auth USER:PASSWORD` requires AUTH (PLAIN or LOGIN) before MAIL; a wrong password gets
aiosmtpd's `535 5.7.8 Authentication credentials invalid`.

Recipients whose local part is `reject` get `550 5.1.1`, those whose local part is `tempfail`
get `451 4.3.0`, to exercise the client's permanent/transient classification.

The process stops on SIGTERM/SIGKILL (the test kills it when done) or when stdin closes.
"""

import argparse
import asyncio
import json
import os
import ssl
import sys
from pathlib import Path

from aiosmtpd.smtp import SMTP, AuthResult, LoginPassword


class Handler:
    def __init__(self, out: Path, implicit_tls: bool):
        self.out = out
        self.implicit_tls = implicit_tls
        self.count = 0

    async def handle_RCPT(self, server, session, envelope, address, rcpt_options):
        local = address.split("@", 1)[0].lower()
        if local == "reject":
            return f"550 5.1.1 <{address}>: no such mailbox here"
        if local == "tempfail":
            return "451 4.3.0 mailbox busy, try again later"
        envelope.rcpt_tos.append(address)
        return "250 2.1.5 Ok"

    async def handle_DATA(self, server, session, envelope):
        self.count += 1
        name = f"{self.count:04d}"
        meta = {
            "mail_from": envelope.mail_from,
            "rcpt_tos": envelope.rcpt_tos,
            "tls": bool(session.ssl) or self.implicit_tls,
            "authenticated": bool(session.authenticated),
            "login": session.auth_data.login.decode() if isinstance(session.auth_data, LoginPassword) else None,
        }
        # Write to a temporary name and rename: a reader never sees half a file.
        for ext, data in ((".json", json.dumps(meta).encode()), (".eml", envelope.original_content)):
            tmp = self.out / f".{name}{ext}.tmp"
            tmp.write_bytes(data)
            os.replace(tmp, self.out / f"{name}{ext}")
        return f"250 2.0.0 Ok: queued as DW{name}"


def make_authenticator(user: str, password: str):
    def authenticator(server, session, envelope, mechanism, auth_data):
        ok = (
            isinstance(auth_data, LoginPassword)
            and auth_data.login.decode() == user
            and auth_data.password.decode() == password
        )
        # handled=False: aiosmtpd then answers itself (235, or 535 on failure).
        return AuthResult(success=ok, handled=False, auth_data=auth_data if ok else None)

    return authenticator


def tls_context(out: Path) -> ssl.SSLContext:
    import trustme

    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    ca.cert_pem.write_to_path(str(out / "ca.pem"))
    trustme.CA().cert_pem.write_to_path(str(out / "other-ca.pem"))
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    cert.configure_cert(ctx)
    return ctx


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=["plain", "starttls", "tls"], default="plain")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--auth", help="USER:PASSWORD required before MAIL")
    ap.add_argument("--port", type=int, default=0, help="port to listen on (default: a free one)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    ctx = tls_context(args.out) if args.mode != "plain" else None
    handler = Handler(args.out, implicit_tls=args.mode == "tls")
    kwargs = dict(hostname="damwatch-test-server", ident="damwatch test SMTP")
    if args.mode == "starttls":
        kwargs.update(tls_context=ctx, require_starttls=True)
    if args.auth:
        user, _, password = args.auth.partition(":")
        kwargs.update(
            authenticator=make_authenticator(user, password),
            auth_required=True,
            # Implicit TLS is encrypted although aiosmtpd does not know it (it only tracks
            # STARTTLS); plain mode never offers AUTH.
            auth_require_tls=args.mode != "tls",
        )

    loop = asyncio.get_running_loop()
    server = await loop.create_server(
        lambda: SMTP(handler, **kwargs),
        host="127.0.0.1",
        port=args.port,
        ssl=ctx if args.mode == "tls" else None,
    )
    port = server.sockets[0].getsockname()[1]
    print(f"READY {port}", flush=True)

    # Stop when the test closes our stdin (or dies): no orphan servers.
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    await reader.read()
    server.close()


if __name__ == "__main__":
    asyncio.run(main())
