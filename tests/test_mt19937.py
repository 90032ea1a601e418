"""The C uniforms are torch.rand's, and so is the generator's state after them."""

import pytest
import torch

from hysteretic_torchrl import clib, mt19937
from hysteretic_torchrl.streams import Streams


@pytest.fixture
def built():
    if mt19937._library() is None:
        pytest.skip("no C compiler here: rand is torch.rand")


@pytest.mark.parametrize("seed", [0, 7, 2**40 + 3])
@pytest.mark.parametrize("before", [0, 1, 623, 624, 625, 1248])
def test_same_numbers_and_state_as_torch(built, seed, before):
    for shape in [(2048,), (2049,), (3, 1000), (624 * 7 + 5,), (4, 20, 2, 27)]:
        ours, torchs = (torch.Generator().manual_seed(seed) for _ in range(2))
        torch.rand(before, generator=ours)
        torch.rand(before, generator=torchs)
        x = mt19937.rand(shape, ours)
        y = torch.rand(shape, generator=torchs)
        assert x.shape == y.shape and x.dtype == y.dtype
        assert torch.equal(x, y)
        assert torch.equal(ours.get_state(), torchs.get_state())
        # and the draws after, torch's own, go on the same
        assert torch.equal(torch.rand(700, generator=ours), torch.rand(700, generator=torchs))


def test_every_number_in_range_and_not_constant(built):
    x = mt19937.rand((100_000,), torch.Generator().manual_seed(1))
    assert float(x.min()) >= 0 and float(x.max()) < 1
    assert abs(float(x.mean()) - 0.5) < 0.01


def test_falls_back_to_torch_where_it_cannot_help(built, monkeypatch):
    calls = []
    real = mt19937.torch.rand

    def counted(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(mt19937.torch, "rand", counted)
    g = torch.Generator().manual_seed(0)
    mt19937.rand((10,), g)  # small
    mt19937.rand((4096,), None)  # the default generator
    assert len(calls) == 2
    mt19937.rand((4096,), g)
    assert len(calls) == 2
    with torch.inference_mode():  # what the loops run in
        ours, torchs = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        assert torch.equal(mt19937.rand((5000,), ours), real((5000,), generator=torchs))


def test_float64_default_dtype_is_torchs():
    saved = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # torch draws 53-bit numbers then
    try:
        x = mt19937.rand((4096,), torch.Generator().manual_seed(0))
        y = torch.rand((4096,), generator=torch.Generator().manual_seed(0))
    finally:
        torch.set_default_dtype(saved)
    assert x.dtype == torch.float64 and torch.equal(x, y)


def test_without_a_compiler_it_is_torch_rand(monkeypatch, tmp_path):
    monkeypatch.setattr(clib, "_LOADED", {})
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    x = mt19937.rand((4096,), torch.Generator().manual_seed(2))
    assert mt19937._library() is None
    assert torch.equal(x, torch.rand((4096,), generator=torch.Generator().manual_seed(2)))


def test_streams_draw_what_each_point_draws_alone(built):
    streams = Streams([3, 4])
    u = streams.rand((2, 3000), batch_dim=0)
    alone = torch.rand((1, 3000), generator=torch.Generator().manual_seed(4))
    assert torch.equal(u[1:], alone)


@pytest.mark.parametrize("shape", [(10,), (3, 1000)])  # torch's draw, and the C one
def test_drawn_into_out_the_same_numbers_in_out(shape):
    ours, torchs = (torch.Generator().manual_seed(5) for _ in range(2))
    out = torch.full(shape, 2.0)
    x = mt19937.rand(shape, ours, out=out)
    assert x.data_ptr() == out.data_ptr()
    assert torch.equal(out, torch.rand(shape, generator=torchs))
    assert torch.equal(ours.get_state(), torchs.get_state())
    # a non-contiguous out gets the same numbers from torch
    wide = torch.full((*shape[:-1], 2 * shape[-1]), 2.0)[..., ::2]
    mt19937.rand(wide.shape, ours, out=wide)
    assert torch.equal(wide, torch.rand(shape, generator=torchs))
    with pytest.raises(ValueError, match="out has shape"):
        mt19937.rand((7,), ours, out=out)


def test_streams_draw_into_out():
    out = torch.empty(4, 3000)
    Streams([3, 4]).rand((4, 3000), 0, out=out)
    assert torch.equal(out, Streams([3, 4]).rand((4, 3000), 0))
