"""DDP (gloo, 2 CPU processes) follows the loss curve of one process on the same global batch."""

from __future__ import annotations

import json
import socket

import pytest
import torch
import torch.multiprocessing as mp

from _training_helpers import (
    ddp_trainer,
    ddp_worker,
    one_thread,  # noqa: F401  (autouse fixture)
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_gloo_ranks_match_one_process(tmp_path):
    single = ddp_trainer(str(tmp_path / "single"))
    single.fit()
    expected = [row["loss"] for row in single.state.step_rows]
    mp.spawn(ddp_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert len(expected) >= 8
    for result in ranks:
        assert result["losses"] == pytest.approx(expected, rel=1e-4, abs=1e-6)
    for key, value in single.model.named_parameters():
        for result in ranks:
            torch.testing.assert_close(torch.tensor(result["weights"][key], dtype=value.dtype),
                                       value.detach(), atol=1e-5, rtol=1e-4, msg=key)
    # BN running statistics: averaged over ranks after every step, so both ranks agree.
    for key in ranks[0]["weights"]:
        assert ranks[0]["weights"][key] == ranks[1]["weights"][key], key
