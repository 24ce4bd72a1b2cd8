"""``xil info`` and ``xil eval`` reach a server that requires a bearer token and mutual TLS
(the ``--token``/``--token-file`` and ``--tls-*`` flags), and ``xil info --model`` picks one of
several served models. Real server, real certificates (openssl)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import SHIPPED_MODEL
from tests.test_operations import pki  # noqa: F401  (the fixture: a CA, server and client certs)
from xil_cli.main import main
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def secured(
    tiny_engine: PolicyEngine,
    pki: Path,  # noqa: F811
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[str, list[str]]]:
    """A token + mutual-TLS server with two models; yields its target and the client flags."""
    tokens = tmp_path_factory.mktemp("auth") / "tokens"
    tokens.write_text(TOKEN + "\n")
    tls = {"cert": pki / "server.pem", "key": pki / "server.key", "client_ca": pki / "ca.pem"}
    config = ServerConfig(port=0, tls=tls, auth_token_file=tokens)
    engines = {"tiny": tiny_engine, "shipped": load_engine(SHIPPED_MODEL)}
    server = PolicyServer(engines, config).start()
    flags = ["--token-file", str(tokens), "--tls-ca", str(pki / "ca.pem")]
    flags += ["--tls-cert", str(pki / "client.pem"), "--tls-key", str(pki / "client.key")]
    yield server.target.replace("127.0.0.1", "localhost"), flags
    server.stop()


def test_info_with_token_and_mtls_picks_the_model(
    secured: tuple[str, list[str]], capsys: pytest.CaptureFixture[str]
) -> None:
    target, flags = secured
    for model in ("tiny", "shipped"):
        assert main(["info", "--server", target, "--model", model, *flags]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["model"] == model
    assert info["chunkLength"] == 10 and info["obsHistory"] == 1  # the shipped model's


def test_info_token_on_the_command_line(
    secured: tuple[str, list[str]], capsys: pytest.CaptureFixture[str]
) -> None:
    target, flags = secured
    tls = flags[2:]
    assert main(["info", "--server", target, "--model", "tiny", "--token", TOKEN, *tls]) == 0
    assert json.loads(capsys.readouterr().out)["model"] == "tiny"


def test_info_without_the_token_is_refused(secured: tuple[str, list[str]]) -> None:
    from clients.client import PolicyError

    target, flags = secured
    with pytest.raises(PolicyError, match="UNAUTHENTICATED"):
        main(["info", "--server", target, *flags[2:]])


def test_client_certificate_needs_its_key(secured: tuple[str, list[str]]) -> None:
    target, flags = secured
    assert main(["info", "--server", target, *flags[:6]]) == 2  # --tls-cert without --tls-key


def test_eval_with_token_and_mtls(
    secured: tuple[str, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target, flags = secured
    report = tmp_path / "r.json"
    argv = ["eval", "--server", target, "--model-name", "shipped", "--episodes", "1"]
    argv += ["--horizon", "20", "--report", str(report), "--quiet", *flags]
    assert main(argv) == 0
    written = json.loads(report.read_text())
    assert written["model"]["name"] == "shipped" and written["per_episode"][0]["length"] == 20
    assert written["requests"] == 2  # two chunks of 10 for 20 steps
    assert TOKEN not in report.read_text()  # the report says a token was used, not which
    assert written["config"]["token"] == "<set>"
