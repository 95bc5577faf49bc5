"""The paper's actor-critic network and the conversions between it and the wire's named arrays.

Appendix of Kartal et al. (2019): 4 conv layers of 32 filters, 3x3, stride 1, padding 1, then a
dense layer of 128 units, then an actor head (6 action logits) and a critic head (state value).
The paper does not name the activation; we use ReLU after every conv and the dense layer (the
common choice in A3C networks of that time). On the 8x8 board this is 299,015 parameters.
``activation="prelu"`` (a named variant) puts a PReLU there instead, whose learned negative
slopes (one per channel or unit, 256 parameters more) are named in the weights
(``conv.1.weight`` ... ``dense_act.weight``), so a checkpoint still says what network it is.

The optional terminal-prediction head (A3C-TP, the authors' follow-up) is one linear unit on the
dense layer with a sigmoid, predicting the fraction of the episode elapsed.
"""
from __future__ import annotations

import contextlib
import warnings
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from env.constants import NUM_ACTIONS
from env.features import NUM_PLANES, plane_count

from .config import ACTIVATIONS, PRECISIONS, WEIGHT_INITS

# Input feature planes (`env.features`, whose docstring gives every plane and its scaling);
# 29 with the optional recent-cells plane (`TrainConfig.recent_cells`).
INPUT_PLANES = (NUM_PLANES, plane_count(recent_cells=True))
CONV_FILTERS = 32
CONV_LAYERS = 4
HIDDEN = 128


BF16_MIN_GAMES = 4
"""The fewest games per worker at which "auto" picks bf16. Below it a worker's acting
batches are so small that autocast's casts outweigh the faster products: on the development
VM (AMX) a bf16 worker made 0.62x fp32's frames/s at 1 game, 0.85x at 2, 1.01x at 4, 1.24x
at 8 (`benchmarks/bench_workers.py --ns 1,2,4,8`, docs/benchmarks.md)."""


class NetOutput(NamedTuple):
    logits: torch.Tensor
    """[B, 6] unnormalised action log-probabilities."""
    value: torch.Tensor
    """[B] state values."""
    terminal: torch.Tensor | None
    """[B] predicted elapsed fraction in (0, 1), or None without the TP head."""


class ActorCritic(nn.Module):
    """Input [B, planes, n, n] float32 feature planes (28, or 29 with the recent-cells
    plane); output `NetOutput`."""

    def __init__(self, board_size: int, terminal_head: bool = False,
                 planes: int = NUM_PLANES, activation: str = "relu") -> None:
        super().__init__()
        if planes not in INPUT_PLANES:
            raise ValueError(f"the network reads {' or '.join(map(str, INPUT_PLANES))} "
                             f"planes, not {planes}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, "
                             f"got {activation!r}")
        self.board_size = board_size
        self.planes = planes
        self.activation = activation
        layers: list[nn.Module] = []
        channels = planes
        for _ in range(CONV_LAYERS):
            layers += [nn.Conv2d(channels, CONV_FILTERS, 3, stride=1, padding=1),
                       _nonlinearity(activation, CONV_FILTERS)]
            channels = CONV_FILTERS
        self.conv = nn.Sequential(*layers)
        self.dense = nn.Linear(CONV_FILTERS * board_size * board_size, HIDDEN)
        self.dense_act = _nonlinearity(activation, HIDDEN)
        self.actor = nn.Linear(HIDDEN, NUM_ACTIONS)
        self.critic = nn.Linear(HIDDEN, 1)
        self.terminal = nn.Linear(HIDDEN, 1) if terminal_head else None
        self.channels_last = False
        self.bf16 = False

    @property
    def recent_cells(self) -> bool:
        """Whether the network reads the recent-cells plane (`env.features.RecentCells`):
        what an evaluator or a policy agent must then encode for it."""
        return self.planes > NUM_PLANES

    def use_channels_last(self) -> ActorCritic:
        """Keep the convolution weights, and feed the convolutions their input, in the
        channels-last memory layout (NHWC), which oneDNN's CPU convolutions run faster on
        here (`docs/benchmarks.md`, Training). Only the memory layout changes: the same
        parameters, shapes and results (to rounding), and ``.grad`` views stay valid."""
        self.conv.to(memory_format=torch.channels_last)
        self.channels_last = True
        # The conv weights' gradients are computed channels-last and added into their
        # contiguous views of the flat gradient vector (one small strided add per layer,
        # measured in the gain): expected, so torch's hint about it is not shown.
        warnings.filterwarnings("ignore", message="grad and param do not obey the gradient "
                                "layout contract")
        return self

    def use_precision(self, precision: str, games: int = BF16_MIN_GAMES) -> ActorCritic:
        """Compute the forward (and so the backward) in ``precision``: "fp32", "bf16" (mixed
        precision: the parameters, their gradients and every output stay float32, the
        convolutions and matrix products run in bfloat16 under CPU autocast), or "auto"
        (`resolve_precision` for a worker of ``games`` games)."""
        self.bf16 = resolve_precision(precision, games) == "bf16"
        return self

    def precision_scope(self) -> Any:
        """A context for many forwards on unchanged weights (a segment's acting): under one
        autocast region torch casts each weight to bfloat16 once and reuses the cast
        (autocast's weight cache lives until the outermost region exits), about a fifth of
        a batch-16 acting forward saved. The weights must not change inside it. A no-op
        in fp32."""
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast("cpu", dtype=torch.bfloat16)

    def forward(self, x: torch.Tensor) -> NetOutput:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            h = self.dense_act(self.dense(self.conv(x).flatten(1)))  # [B, 128]
            logits, value = self.actor(h), self.critic(h)
            terminal = None
            if self.terminal is not None:
                terminal = torch.sigmoid(self.terminal(h).float()).squeeze(1)
        # Losses, softmax and sampling always see float32 (a no-op without autocast).
        return NetOutput(logits.float(), value.float().squeeze(1), terminal)


PRELU_SLOPE = 0.25
"""Every PReLU slope's first value (He et al. 2015's), which `orthogonal_init`'s gain
also assumes."""


def _nonlinearity(activation: str, width: int) -> nn.Module:
    if activation == "prelu":
        return nn.PReLU(width, init=PRELU_SLOPE)
    # In place: a convolution's (or the dense layer's) output is only read by its ReLU
    # (which keeps its own output for the backward), so no second activation tensor is
    # needed; the same numbers, a few percent of a worker's loop (docs/benchmarks.md).
    return nn.ReLU(inplace=True)


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices natively (AMX tiles or AVX512-BF16):
    there bf16 autocast runs the paper's network about 2.2x faster in a microbenchmark and a
    worker about 1.3x (`docs/benchmarks.md`);
    elsewhere it would be emulated, and slower than float32."""
    cpu = getattr(torch, "cpu", None)
    try:
        return bool(cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported())
    except AttributeError:  # an older torch without the probes: take the safe side
        return False


def resolve_precision(precision: str, games: int = BF16_MIN_GAMES) -> str:
    """"fp32" or "bf16" for a `PRECISIONS` name. "auto" is bf16 where `native_bf16` finds
    bfloat16 matrix units and the worker plays at least `BF16_MIN_GAMES` games at once,
    fp32 otherwise (the paper's one game per worker runs faster in fp32)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bf16" if games >= BF16_MIN_GAMES and native_bf16() else "fp32"
    return precision


def build_model(board_size: int, terminal_head: bool = False, seed: int | None = None,
                planes: int = NUM_PLANES, init: str = "default",
                activation: str = "relu") -> ActorCritic:
    """A freshly initialised network, seeded when ``seed`` is given: PyTorch's default init,
    or ``init="orthogonal"`` (`orthogonal_init`)."""
    if init not in WEIGHT_INITS:
        raise ValueError(f"init must be one of {', '.join(WEIGHT_INITS)}, got {init!r}")
    if seed is None:
        return _fresh(board_size, terminal_head, planes, init, activation)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _fresh(board_size, terminal_head, planes, init, activation)


def _fresh(board_size: int, terminal_head: bool, planes: int, init: str,
           activation: str) -> ActorCritic:
    model = ActorCritic(board_size, terminal_head, planes, activation)
    if init == "orthogonal":
        orthogonal_init(model)
    return model


def orthogonal_init(model: ActorCritic) -> None:
    """Orthogonal weights and zero biases, as common A3C and PPO code draws them (not in the
    paper, which names no init): gain sqrt(2) (ReLU's) for the convolutions and the dense
    layer, so that a state's features keep their scale through the five layers; 0.01 for the
    actor, so that the first policy is near uniform; 1 for the critic and the TP head.
    PyTorch's default init shrinks the signal layer by layer: over states of real games its
    initial logits vary by about 1e-3 from state to state (`network_health`)."""
    relu_gain = (nn.init.calculate_gain("leaky_relu", PRELU_SLOPE) if model.activation == "prelu"
                 else nn.init.calculate_gain("relu"))
    with torch.no_grad():
        for layer in [m for m in model.conv if isinstance(m, nn.Conv2d)] + [model.dense]:
            nn.init.orthogonal_(layer.weight, gain=relu_gain)
            layer.bias.zero_()
        heads = [(model.actor, 0.01), (model.critic, 1.0)]
        if model.terminal is not None:
            heads.append((model.terminal, 1.0))
        for head, gain in heads:
            nn.init.orthogonal_(head.weight, gain=gain)
            head.bias.zero_()


class NetworkHealth(NamedTuple):
    responsive: int
    """Dense units whose output varies over the batch: 0 means the network's policy and
    value no longer depend on the board (every unit dead, or stuck at a constant)."""
    units: int
    logit_spread: float
    """The logits' standard deviation over the batch, averaged over the 6 actions."""


def network_health(model: ActorCritic, x: torch.Tensor) -> NetworkHealth:
    """How much of the network still responds to its input, over the states ``x``
    ([B, planes, n, n]). A ReLU unit whose input is negative for every state passes no
    gradient, so a network with no responsive dense unit can never learn again: its
    convolutions get no gradient and its heads see a constant."""
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=model.bf16):
        if model.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        h = model.dense_act(model.dense(model.conv(x).flatten(1))).float()  # as the worker plays
        logits = model.actor(h).float()
    return health_of(h, logits)


def health_of(dense: torch.Tensor, logits: torch.Tensor) -> NetworkHealth:
    """`network_health` from a batch's dense-layer outputs ([B, 128], after their nonlinearity) and
    logits ([B, 6]), for a caller that has them already (pure)."""
    if len(dense) < 2:
        return NetworkHealth(0, dense.shape[1], 0.0)
    responsive = int((dense.std(0) > 1e-6).sum())
    return NetworkHealth(responsive, dense.shape[1], float(logits.std(0).mean()))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def get_weights(model: nn.Module) -> dict[str, np.ndarray]:
    """The parameters as named float32 arrays (copies: the caller may keep them)."""
    return {name: p.detach().cpu().numpy().astype(np.float32, copy=True)
            for name, p in model.named_parameters()}


def get_gradients(model: nn.Module, copy: bool = True) -> dict[str, np.ndarray]:
    """The accumulated ``.grad`` of every parameter as named float32 arrays (zeros where a
    parameter took no part in the loss, so the server always receives the full set).

    ``copy=False`` returns views of the ``.grad`` tensors (no 1.2 MB copy per update): valid
    until the next backward, and only safe when the caller zeroes with ``set_to_none=True``
    (which gives the next backward fresh tensors) or is done with them by then."""
    grads = {}
    for name, p in model.named_parameters():
        g = p.grad
        if g is None:
            grads[name] = np.zeros(p.shape, np.float32)
        else:
            arr = g.detach().cpu().numpy()
            grads[name] = arr.copy() if copy else arr
    return grads


class FlatGradients:
    """Every parameter's ``.grad`` as a view into one flat float32 vector, in
    ``named_parameters`` order: a backward then writes the whole gradient where the wire
    wants it, and `packed` hands that vector to the protocol as it is (no 1.2 MB packing
    copy per push). Autograd accumulates into an existing ``.grad`` in place, so the views
    hold as long as the model is zeroed through `zero` (never ``zero_grad(set_to_none=True)``);
    `check` says whether they still do."""

    def __init__(self, model: nn.Module) -> None:
        from parameter_server.protocol import layout_of_shapes

        named = list(model.named_parameters())
        self.flat = torch.zeros(sum(p.numel() for _, p in named), dtype=torch.float32)
        self.layout = layout_of_shapes(tuple((name, tuple(p.shape)) for name, p in named))
        self._params = [p for _, p in named]
        self._views = []
        offset = 0
        for _, p in named:
            view = self.flat[offset:offset + p.numel()].view_as(p)
            p.grad = view
            self._views.append(view)
            offset += p.numel()
        self._array = self.flat.numpy()

    def zero(self) -> None:
        self.flat.zero_()

    def check(self) -> bool:
        """Whether every ``.grad`` is still its view of the flat vector."""
        return all(p.grad is v for p, v in zip(self._params, self._views))

    def gather(self) -> None:
        """Copy gradients that autograd put elsewhere back into the vector (and re-point the
        ``.grad``): a fallback that keeps `packed` right whatever happened."""
        for p, v in zip(self._params, self._views):
            if p.grad is not v:
                if p.grad is None:
                    v.zero_()
                else:
                    v.copy_(p.grad)
                p.grad = v

    def packed(self):
        """The gradient as a `parameter_server.protocol.Packed` over the flat vector itself:
        valid until the next backward (the caller pushes it before that)."""
        from parameter_server.protocol import Packed

        return Packed(self.layout, self._array)

    def named(self) -> dict[str, np.ndarray]:
        """The same gradient as named arrays (views of the vector)."""
        return {name: self._array[off:off + size].reshape(shape) for name, shape, off, size in
                zip(self.layout.names, self.layout.shapes, self.layout.offsets,
                    self.layout.sizes)}


class WeightsMismatch(ValueError):
    """Weights whose names or shapes do not fit the local network (e.g. a server started for
    another board size, or with/without the terminal-prediction head)."""


def set_weights(model: nn.Module, weights: dict[str, np.ndarray]) -> None:
    """Load named arrays into the model in place, after checking names, shapes and finiteness."""
    params = dict(model.named_parameters())
    missing = sorted(set(params) - set(weights))
    extra = sorted(set(weights) - set(params))
    if missing or extra:
        raise WeightsMismatch(f"weights do not fit the network: missing {missing}, "
                              f"unexpected {extra}")
    with torch.no_grad():
        for name, p in params.items():
            w = np.asarray(weights[name])
            if tuple(w.shape) != tuple(p.shape):
                raise WeightsMismatch(f"{name}: shape {tuple(w.shape)}, network has "
                                      f"{tuple(p.shape)}")
            if not np.all(np.isfinite(w)):
                raise WeightsMismatch(f"{name}: weights contain NaN or Inf")
            p.copy_(torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32)))


def initial_weights(board_size: int, terminal_head: bool = False, seed: int = 0,
                    planes: int = NUM_PLANES, init: str = "default",
                    activation: str = "relu") -> dict[str, np.ndarray]:
    """What the parameter server starts from: a seeded fresh network's weights."""
    return get_weights(build_model(board_size, terminal_head, seed, planes, init, activation))


def model_for_weights(weights: dict[str, np.ndarray]) -> ActorCritic:
    """A network shaped for ``weights`` (board size from the dense layer, input planes from
    the first convolution, TP head if present, PReLU if its slopes are), with the weights
    loaded: what an evaluator needs from a checkpoint alone."""
    if "dense.weight" not in weights or "conv.0.weight" not in weights:
        raise WeightsMismatch("weights have no 'dense.weight' or 'conv.0.weight': not this "
                              "project's network")
    planes = int(weights["conv.0.weight"].shape[1])
    if planes not in INPUT_PLANES:
        raise WeightsMismatch(f"conv.0.weight reads {planes} planes; the network reads "
                              f"{' or '.join(map(str, INPUT_PLANES))}")
    cells = weights["dense.weight"].shape[1] // CONV_FILTERS
    board_size = int(round(cells ** 0.5))
    if board_size * board_size * CONV_FILTERS != weights["dense.weight"].shape[1]:
        raise WeightsMismatch(f"dense.weight shape {weights['dense.weight'].shape} fits no "
                              f"square board")
    model = ActorCritic(board_size, terminal_head="terminal.weight" in weights, planes=planes,
                        activation="prelu" if "dense_act.weight" in weights else "relu")
    set_weights(model, weights)
    return model
