"""`helios serve` (a place database as an HTTP service) and `helios token add` (its tokens)."""

from __future__ import annotations

from pathlib import Path

import typer

from helios_lpr.cli.app import app, fail

token_app = typer.Typer(help="Bearer tokens of `helios serve`.", no_args_is_help=True)
app.add_typer(token_app, name="token")


@token_app.command("add")
def token_add_cmd(
    file: Path = typer.Argument(..., help="Token file (created if missing; only hashes stored)."),
    robot: str = typer.Option(..., "--robot", help="Robot name recorded with its places."),
    scope: str = typer.Option("read", "--scope", help="read (query) or write (add and query)."),
) -> None:
    """Make a bearer token for one robot, print it once and store only its SHA-256 in FILE.

    Examples:\n
      helios token add tokens.json --robot ouster-car --scope write\n
      helios token add tokens.json --robot dashboard --scope read
    """
    from helios_lpr.places.tokens import add_token

    try:
        token = add_token(file, robot, scope)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    typer.echo(token)
    typer.echo(f"(token of {robot}, scope {scope}: shown once; {file} holds its hash)", err=True)


@app.command("serve")
def serve_cmd(
    database: Path = typer.Argument(..., help="SQLite place database the service owns."),
    tokens: Path = typer.Option(..., "--tokens", help="Token file of `helios token add`."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface (0.0.0.0: every one)."),
    port: int = typer.Option(8765, "--port", min=0, max=65535),
    method: str | None = typer.Option(
        None, "--method", help="Method of a new database (an existing one: its recorded one)."
    ),
    weights: str | None = typer.Option(None, "--weights", help="Weights of a new model database."),
    index: str = typer.Option(
        "faiss", "--index", help="Descriptor index: faiss, or milvus:URI (a milvus-lite file)."
    ),
    max_body_mb: float = typer.Option(8.0, "--max-body-mb", min=0.001, help="Largest request."),
    ssl_keyfile: Path | None = typer.Option(None, "--ssl-keyfile", help="TLS key (uvicorn)."),
    ssl_certfile: Path | None = typer.Option(None, "--ssl-certfile", help="TLS certificate."),
) -> None:
    """Serve a place database to a fleet: robots add and query places over HTTP (FastAPI).

    GET /health answers 200 once it serves. Clients: PlaceDatabase.open("http://HOST:PORT",
    token=...) or `helios places add|query http://HOST:PORT ... --token T`.

    Examples:\n
      helios token add tokens.json --robot car1 --scope write\n
      helios serve map.sqlite --tokens tokens.json --method solid --port 8765\n
      helios serve map.sqlite --tokens tokens.json --host 0.0.0.0 --ssl-keyfile key.pem
      --ssl-certfile cert.pem\n
      helios serve map.sqlite --tokens tokens.json --index milvus:http://milvus:19530
    """
    try:
        import uvicorn

        from helios_lpr.places import PlaceDatabase
        from helios_lpr.places.service import create_app
        from helios_lpr.places.tokens import TokenStore
    except ImportError as exc:
        fail(f"helios serve needs the serve extra: pip install 'helios-lpr[serve]' ({exc})")
    try:
        if not tokens.is_file():
            raise ValueError(f"{tokens}: no token file (make one with helios token add)")
        store = TokenStore(tokens)
        if (ssl_keyfile is None) != (ssl_certfile is None):
            raise ValueError("--ssl-keyfile and --ssl-certfile go together")
        db = PlaceDatabase.open(database, method=method, weights=weights, index=index)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    try:
        service = create_app(db, store, int(max_body_mb * (1 << 20)))
        uvicorn.run(
            service,
            host=host,
            port=port,
            log_level="warning",
            ssl_keyfile=None if ssl_keyfile is None else str(ssl_keyfile),
            ssl_certfile=None if ssl_certfile is None else str(ssl_certfile),
        )
    finally:
        db.close()
