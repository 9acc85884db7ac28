"""PhasePlan model: observation encoder E, ordered future-phase planner, plan-conditioned
flow-matching action expert; then what the baselines, the control and the studies add.

Implements Sec. 2.2 (ordered planner, Eq. 3-4), Sec. 2.3 (plan-conditioned action generation,
Eq. 5-7), Sec. 2.4 (two-stage training, inference Eq. 8) and the baselines and ablations of
Sec. 3.2 and 4.3, on a small pi0.5-style base policy: observation prefix E(o_t), an action
expert with adaRMSNorm time conditioning, and flow matching with pi0/pi0.5's conventions.
The file reads in the paper's order: the config, E, the planner and L_phase, the plan feature,
f_M, the expert whose norms apply Eq. (7), flow matching, the model and one-pass sampling; the
marked section after it holds what the other methods add and METHOD_TABLE, the one place a
method is described.

Usage:
    cfg = make_config("tiny", method="phaseplan")
    model = PhasePlanModel(cfg)
    params = model.set_stage(1); losses = model.stage1_loss(batch)   # {"loss", "phase"}
    actions = model.sample_actions(batch)                             # (B, H, d_a)

Equation map:
    Eq. (1) o_t = (I_head, I_wrist, s_t, l)            batch keys; ObservationEncoder -> X_t
    Eq. (2) A_t = (a_{t+1}, ..., a_{t+H})              batch["actions"]; sample_actions
    Eq. (3) Q_{t,h} = P(u_h, X_t), p = softmax(W_z Q)  OrderedPlanner, PhasePlanModel.plan
    Eq. (4) L_phase                                    phase_loss, PhasePlanModel.stage1_loss
    Eq. (5) e_bar = E_z^T p, e = W_Q Q + W_P e_bar     PlanConditioner.plan_feature
    Eq. (6) (gamma, beta) = f_M(e)                     PlanConditioner.forward
    Eq. (7) x~ = (1 + gamma) * RMSNorm(x) + beta       modulate, AdaRMSNorm, ExpertBlock
    Eq. (8) o_t -> (Q, p) -> A_t                       PhasePlanModel.sample_actions
    flow matching (pi0/pi0.5 convention)               sample_tau, flow_interpolate, flow_loss,
                                                       euler_sample, ActionExpert
    Sec. 4.3 box-level supervision, attention share    box_attention_share, box_loss
    Sec. 4.3 inverse-phase-frequency weights           inverse_frequency_weights, position_weights

Batch (dict of tensors): "head", "wrist" (B, 3, S, S) float in [-1, 1]; "state" (B, d_s)
normalized; "tokens" (B, L) long and "token_mask" (B, L) bool (see tokenize); "actions"
(B, H, d_a) normalized; "phase" (B, H) long, the labels z_{t+h}; "valid" (B, H) bool,
False for positions past the episode end.

Stages (PhasePlanModel.set_stage; one loss each, compute_loss(batch, stage) picks it):
0 = pretrain_loss, base pretraining (E + action expert, L_flow, no plan); 1 = stage1_loss, the
planner (L_phase on the frozen base); 2 = stage2_loss, action adaptation (L_flow, plus the
method's auxiliary loss). E is frozen in stages 1 and 2 for every method.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

# ----------------------------------------------------------------------------- the config
PROPRIO = ("joints+hand", "hand")  # ModelConfig.proprio: the state E reads (the state's last entry is the hand)
PAD, UNK = "<pad>", "<unk>"
# the instruction words: the task's, then the pretraining mixture's (conveyor.MIXTURE), appended so the task's
# indices stay
VOCAB = (PAD, UNK) + tuple(
    "pick up grasp the a red white blue package packages box from off conveyor belt and then place put drop it "
    "in into on to basket bin wait for release return home move ignore target sort "
    "green yellow table stopped gripper above stay at position".split()
)


@dataclass
class ModelConfig:
    """Model hyper-parameters; make_config(preset, **overrides) builds one from a preset."""

    image_size: int = 64  # side S of the square head / wrist images (pixels)
    d_s: int = 8  # robot-state dimension (7 joints + hand)
    d_a: int = 8  # action dimension (7 joint targets + hand command)
    H: int = 16  # action-chunk length = number of phase queries u_1..u_H
    n_phases: int = 4  # |Z|: WAIT, ACT, RELEASE, RETURN_HOME (data.PHASES)
    vocab: tuple = VOCAB  # instruction word vocabulary (index 0 <pad>, 1 <unk>)
    max_tokens: int = 16  # instruction length L (tokenize's max_len)
    d_model: int = 96  # width of the encoder, planner, plan path and action expert
    n_heads: int = 4  # attention heads in every attention layer
    mlp_ratio: int = 4  # MLP hidden width = mlp_ratio * d_model
    cnn_channels: int = 32  # channels of the image CNN's hidden convolutions
    cnn_downsample: int = 4  # stride-2 convs; tokens per view = (S / 2**cnn_downsample)**2
    enc_layers: int = 2  # transformer layers of E over [image, state, word] tokens
    proprio: str = "joints+hand"  # PROPRIO: what of the state (d_s,) E reads; "hand": the hand closure alone (the
    #                               joint positions zeroed), so the arm's place comes from the images
    planner_layers: int = 2  # planner layers (cross-attention to X_t + MLP)
    expert_layers: int = 3  # action-expert blocks (self-attn, cross-attn to X_t, MLP)
    planner_queries: str = "independent"  # "independent" (no query-query attention) | "interactive"
    planner_inputs: str = "full"  # "full" X_t | "state_language" (image tokens dropped)
    method: str = "phaseplan"  # a name of METHOD_TABLE
    num_steps: int = 10  # Euler steps of the sampler (dt = -1 / num_steps)
    time_min_period: float = 4e-3  # sinusoidal time embedding, smallest period (pi0.5)
    time_max_period: float = 4.0  # sinusoidal time embedding, largest period (pi0.5)
    hist_weight: float = 1.0  # weight of KL(y || p_hat) added to L_flow (`histogram`, stage 2)
    phase_weight: float = 1.0  # weight of L_phase added to L_flow (`unfrozen`, stage 2)

    def __post_init__(self):
        assert self.method in METHODS, f"unknown method {self.method!r}"
        assert self.planner_queries in ("independent", "interactive"), self.planner_queries
        assert self.planner_inputs in ("full", "state_language"), self.planner_inputs
        assert self.proprio in PROPRIO, self.proprio
        assert self.image_size % 2**self.cnn_downsample == 0 and self.d_model % (2 * self.n_heads) == 0


PRESETS = {
    # tests: a few seconds on a CPU (the datasets' 64x64 images, 16 tokens per view)
    "tiny": dict(
        image_size=64,
        cnn_channels=8,
        cnn_downsample=4,
        max_tokens=8,
        d_model=32,
        n_heads=2,
        mlp_ratio=2,
        enc_layers=1,
        planner_layers=1,
        expert_layers=2,
    ),
    # the main job: trains in minutes on a 2-core CPU (64x64 images, 16 tokens per view). E reads the hand
    # closure alone of the state: with the joints it keyed the grasp on the arm's place, not on the package
    # in the wrist view
    "default": dict(proprio="hand"),
    # paper scale (GPU): larger images and widths
    "paper": dict(
        image_size=224,
        cnn_channels=64,
        cnn_downsample=4,
        max_tokens=32,
        d_model=512,
        n_heads=8,
        enc_layers=6,
        planner_layers=4,
        expert_layers=6,
    ),
}


def make_config(preset="default", **overrides) -> ModelConfig:
    """A ModelConfig from a named preset ("tiny" | "default" | "paper") with fields overridden."""
    return replace(ModelConfig(**PRESETS[preset]), **overrides)


def grid_side(cfg) -> int:
    """Side of each view's token grid: S / 2**cnn_downsample (4 for the default's 64 x 64 images)."""
    return cfg.image_size // 2**cfg.cnn_downsample


def n_image_tokens(cfg) -> int:
    """Image tokens in X_t: head + wrist views, each its grid (head grid first)."""
    return 2 * grid_side(cfg) ** 2


# ----------------------------------------------------------------------------- E(o_t) -> X_t
def mlp(d_in, d_hidden, d_out):
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(approximate="tanh"), nn.Linear(d_hidden, d_out))


class Attention(nn.Module):
    """Multi-head attention. kv(y) computes keys/values separately so a fixed context
    (the prefix X_t) can be projected once and reused."""

    def __init__(self, d, n_heads):
        super().__init__()
        self.n_heads = n_heads
        self.W_q, self.W_k, self.W_v, self.W_o = (nn.Linear(d, d) for _ in range(4))

    def split(self, y):  # (B, N, D) -> (B, heads, N, D / heads)
        return y.unflatten(-1, (self.n_heads, -1)).transpose(1, 2)

    def kv(self, y):
        return self.split(self.W_k(y)), self.split(self.W_v(y))

    def forward(self, x, kv, mask=None, weights=False):
        """(B, N_q, D); with `weights`, also the attention probabilities (B, heads, N_q, N_k)."""
        q = self.split(self.W_q(x))  # (B, heads, N_q, d_h)
        k, v = kv  # (B, heads, N_k, d_h)
        scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])  # (B, heads, N_q, N_k)
        if mask is not None:  # mask (B, N_k), True = key
            scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
        alpha = scores.softmax(-1)  # (B, heads, N_q, N_k)
        out = self.W_o((alpha @ v).transpose(1, 2).flatten(2))  # (B, N_q, D)
        return (out, alpha) if weights else out


class EncoderBlock(nn.Module):
    """Pre-norm transformer layer: self-attention over all tokens, MLP."""

    def __init__(self, cfg):
        super().__init__()
        D = cfg.d_model
        self.norm1, self.attn = nn.RMSNorm(D, eps=1e-6), Attention(D, cfg.n_heads)
        self.norm2, self.mlp = nn.RMSNorm(D, eps=1e-6), mlp(D, cfg.mlp_ratio * D, D)

    def forward(self, x, mask):
        h = self.norm1(x)
        x = x + self.attn(h, self.attn.kv(h), mask)
        return x + self.mlp(self.norm2(x))


def tokenize(text, vocab=VOCAB, max_len=16):
    """Word tokenizer: lower-case words -> indices in `vocab` (unknown words -> <unk>),
    truncated/padded with <pad> to max_len. text: a string or a list of strings.
    Returns ids (B, max_len) long and mask (B, max_len) bool (True = a word); B = 1 for a string."""
    texts = [text] if isinstance(text, str) else list(text)
    index = {w: i for i, w in enumerate(vocab)}
    ids = torch.full((len(texts), max_len), index[PAD], dtype=torch.long)
    for b, t in enumerate(texts):
        words = re.findall(r"[a-z0-9]+", t.lower())[:max_len]
        ids[b, : len(words)] = torch.tensor([index.get(w, index[UNK]) for w in words], dtype=torch.long)
    return ids, ids != index[PAD]


class ObservationEncoder(nn.Module):
    """E(o_t) -> X_t (Eq. 1, Sec. 2.2): image tokens of the head and wrist views (a small
    CNN shared by both views + 2-D position and learned view embeddings), one state token,
    instruction word tokens, then enc_layers transformer layers.
    Returns X_t (B, N, D) and its key mask (B, N); N = n_image_tokens + 1 + L."""

    def __init__(self, cfg):
        super().__init__()
        D, c, n = cfg.d_model, cfg.cnn_channels, cfg.cnn_downsample
        chans = [3] + [c] * (n - 1) + [D]
        layers = []
        for i in range(n):
            layers += [nn.Conv2d(chans[i], chans[i + 1], 3, stride=2, padding=1), nn.GELU()]
        self.cnn = nn.Sequential(*layers[:-1])  # last conv is the linear token projection
        self.n_image_tokens = n_image_tokens(cfg)
        self.image_pos = nn.Parameter(0.02 * torch.randn(grid_side(cfg) ** 2, D))
        self.view_emb = nn.Parameter(0.02 * torch.randn(2, D))  # 0 = head, 1 = wrist
        self.state_proj = nn.Linear(cfg.d_s, D)
        seen = torch.ones(cfg.d_s) if cfg.proprio == "joints+hand" else torch.eye(cfg.d_s)[-1]  # (d_s,)
        self.register_buffer("state_seen", seen, persistent=False)
        self.word_emb = nn.Embedding(len(cfg.vocab), D)
        self.word_pos = nn.Parameter(0.02 * torch.randn(cfg.max_tokens, D))
        self.blocks = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.enc_layers))
        self.norm = nn.RMSNorm(D, eps=1e-6)
        # The "state_language" ablation: no token may read the images, so they are masked out
        # of every attention (masking them only in the planner would let E leak them in).
        self.images_visible = cfg.planner_inputs != "state_language"

    def image_tokens(self, image, view):
        tokens = self.cnn(image).flatten(2).transpose(1, 2) + self.image_pos  # (B, S'^2, D)
        return tokens + self.view_emb[view]

    def forward(self, batch):
        head = self.image_tokens(batch["head"], 0)  # (B, N_v, D)
        wrist = self.image_tokens(batch["wrist"], 1)  # (B, N_v, D)
        state = self.state_proj(batch["state"] * self.state_seen)[:, None]  # (B, 1, D); unseen entries 0
        tokens = batch["tokens"]
        words = self.word_emb(tokens) + self.word_pos[: tokens.shape[1]]  # (B, L, D)
        X_t = torch.cat([head, wrist, state, words], 1)  # (B, N, D)
        always = torch.ones(X_t.shape[0], self.n_image_tokens + 1, dtype=torch.bool, device=X_t.device)
        always[:, : self.n_image_tokens] = self.images_visible
        X_mask = torch.cat([always, batch["token_mask"].bool()], 1)  # (B, N)
        for block in self.blocks:
            X_t = block(X_t, X_mask)
        return self.norm(X_t), X_mask


# ----------------------------------------------------------------------------- planner, Eq. (3)-(4)
class PlannerLayer(nn.Module):
    """Queries read X_t by cross-attention, then a per-token MLP. Only in interactive mode is
    there self-attention among the queries; without it Q_{t,h} depends on u_h and X_t only."""

    def __init__(self, cfg):
        super().__init__()
        D = cfg.d_model
        interactive = cfg.planner_queries == "interactive"
        self.norm_s = nn.RMSNorm(D, eps=1e-6) if interactive else None
        self.self_attn = Attention(D, cfg.n_heads) if interactive else None
        self.norm_q, self.norm_x = nn.RMSNorm(D, eps=1e-6), nn.RMSNorm(D, eps=1e-6)
        self.cross_attn = Attention(D, cfg.n_heads)
        self.norm_m, self.mlp = nn.RMSNorm(D, eps=1e-6), mlp(D, cfg.mlp_ratio * D, D)

    def forward(self, q, X_t, X_mask):
        """(B, H, D) and the cross-attention probabilities over X_t (B, heads, H, N)."""
        if self.self_attn is not None:  # interactive queries
            h = self.norm_s(q)
            q = q + self.self_attn(h, self.self_attn.kv(h))  # (B, H, D)
        read, alpha = self.cross_attn(self.norm_q(q), self.cross_attn.kv(self.norm_x(X_t)), X_mask, weights=True)
        q = q + read
        return q + self.mlp(self.norm_m(q)), alpha  # (B, H, D), (B, heads, H, N)


class OrderedPlanner(nn.Module):
    """Eq. (3): Q_{t,h} = P_{θ_P}(u_h, X_t), p_{t,h} = softmax(W_z Q_{t,h} + b_z). forward returns Q (B, n, D)
    and the logits (B, n, K); n = H (histogram_film: one query predicting the window histogram)."""

    def __init__(self, cfg, n_queries=None):
        super().__init__()
        n = cfg.H if n_queries is None else n_queries
        self.u = nn.Parameter(0.02 * torch.randn(n, cfg.d_model))  # (n, D) learnable phase queries
        self.layers = nn.ModuleList(PlannerLayer(cfg) for _ in range(cfg.planner_layers))
        self.norm = nn.RMSNorm(cfg.d_model, eps=1e-6)
        self.W_z = nn.Linear(cfg.d_model, cfg.n_phases)  # W_z, b_z
        self.skip = n_image_tokens(cfg) if cfg.planner_inputs == "state_language" else 0

    def forward(self, X_t, X_mask, attention=False):
        """With `attention`, also alpha (B, H, N): each query's cross-attention over X_t's N tokens,
        averaged over heads and layers (the image tokens come first; "state_language" has none)."""
        X_t, X_mask = X_t[:, self.skip :], X_mask[:, self.skip :]  # "state_language": no image tokens
        q = self.u.expand(X_t.shape[0], -1, -1)  # (B, H, D)
        alphas = []
        for layer in self.layers:
            q, alpha = layer(q, X_t, X_mask)
            if attention:
                alphas.append(alpha.mean(1))  # (B, H, N)
        Q = self.norm(q)  # (B, H, D) planning representations
        if attention:
            return Q, self.W_z(Q), torch.stack(alphas).mean(0)
        return Q, self.W_z(Q)  # (B, H, K) logits; p = softmax


def phase_loss(logits, z, valid):
    """Eq. (4): L_phase = -(1 / Σ_t |V_t|) Σ_t Σ_{h ∈ V_t} log p_{t,h}[z_{t+h}].
    logits (B, H, K), z (B, H) long, valid (B, H) bool; invalid positions are never read."""
    z = torch.where(valid, z, torch.zeros_like(z))
    nll = -logits.log_softmax(-1).gather(-1, z[..., None])[..., 0]  # (B, H)
    return torch.where(valid, nll, torch.zeros_like(nll)).sum() / valid.sum().clamp_min(1)


# ----------------------------------------------------------------------------- plan path, Eq. (5)-(6)
class PlanConditioner(nn.Module):
    """Eq. (5)-(6): plan features e and the per-position modulation (gamma, beta) = f_M(e), each
    (B, n, expert_layers, D), one pair per expert block; n = H (histogram_film: 1, one global pair)."""

    def __init__(self, cfg, use_Q=True):
        super().__init__()
        D, self.n_layers = cfg.d_model, cfg.expert_layers
        self.E_z = nn.Parameter(0.02 * torch.randn(cfg.n_phases, D))  # (K, D) phase embedding matrix
        self.W_Q = nn.Linear(D, D) if use_Q else None  # phase_id / histogram_film: no Q
        self.W_P = nn.Linear(D, D)
        self.f_M = mlp(D, D, 2 * self.n_layers * D)  # f_{θ_M}, applied per position
        nn.init.zeros_(self.f_M[-1].weight)  # final projection zero-initialised:
        nn.init.zeros_(self.f_M[-1].bias)  # gamma = beta = 0 at the start

    def plan_feature(self, Q, p):
        e_bar = p @ self.E_z  # Eq. (5): e_bar = E_z^T p   (B, n, D)
        if self.W_Q is None:
            return self.W_P(e_bar)  # (B, n, D)
        # Eq. (5): e_{t,h} = W_Q Q_{t,h} + W_P E_z^T p_{t,h}
        return self.W_Q(Q) + self.W_P(e_bar)  # (B, n, D)

    def forward(self, Q, p):
        e = self.plan_feature(Q, p)  # (B, n, D)
        return self.f_M(e).unflatten(-1, (2, self.n_layers, -1)).unbind(2)  # Eq. (6): gamma, beta (B, n, L, D)


# ----------------------------------------------------------------------------- action expert, Eq. (7)
def sinusoidal_time_embedding(tau, dim, min_period=4e-3, max_period=4.0):
    """pi0/pi0.5 sine-cosine embedding of the flow time tau: (B,) -> (B, dim)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=tau.device, dtype=tau.dtype)
    period = min_period * (max_period / min_period) ** fraction  # (dim / 2,)
    angle = tau[:, None] * (2 * math.pi / period)[None]  # (B, dim / 2)
    return torch.cat([angle.sin(), angle.cos()], -1)


def rms_norm(x, eps=1e-6):
    """RMSNorm without a learned scale (the adaRMSNorm modulation supplies it)."""
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)


def modulate(x, gamma, beta):
    # Eq. (7): x~_{t,h} = (1 + gamma_{t,h}) ⊙ RMSNorm(x_{t,h}) + beta_{t,h}   (B, H, D)
    return (1 + gamma) * rms_norm(x) + beta


class AdaRMSNorm(nn.Module):
    """pi0.5's adaRMSNorm: RMSNorm(x) * (1 + scale) + shift and a residual gate, (scale, shift, gate) =
    Linear(c) of the time condition c, zero-initialised. The plan's (gamma, beta) add to (scale, shift):
    Eq. (7) on top of the time modulation; with gamma = beta = 0 it is the base norm exactly."""

    def __init__(self, D, gated=True):
        super().__init__()
        self.n = 3 if gated else 2
        self.mod = nn.Linear(D, self.n * D)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, x, c, gamma=None, beta=None):
        scale, shift, *gate = self.mod(c)[:, None].chunk(self.n, -1)  # (B, 1, D) each
        if gamma is not None:  # per position h (or global)
            scale, shift = scale + gamma, shift + beta  # (B, H, D)
        return modulate(x, scale, shift), (gate[0] if gate else None)  # Eq. (7)


class ExpertBlock(nn.Module):
    """[self-attention over the chunk, cross-attention to the prefix X_t, MLP], each behind
    an adaRMSNorm (time + plan modulation) and a gated residual, as in pi0.5."""

    def __init__(self, cfg):
        super().__init__()
        D = cfg.d_model
        self.norm1, self.self_attn = AdaRMSNorm(D), Attention(D, cfg.n_heads)
        self.norm2, self.cross_attn = AdaRMSNorm(D), Attention(D, cfg.n_heads)
        self.prefix_norm = nn.RMSNorm(D, eps=1e-6)
        self.norm3, self.mlp = AdaRMSNorm(D), mlp(D, cfg.mlp_ratio * D, D)

    def prefix_kv(self, X_t):
        """Keys/values of the prefix: they depend on X_t only, so once per chunk."""
        return self.cross_attn.kv(self.prefix_norm(X_t))  # 2 x (B, heads, N, d_h)

    def forward(self, x, c, kv, X_mask, gamma=None, beta=None):
        h, g = self.norm1(x, c, gamma, beta)
        x = x + g * self.self_attn(h, self.self_attn.kv(h))  # (B, H, D)
        h, g = self.norm2(x, c, gamma, beta)
        x = x + g * self.cross_attn(h, kv, X_mask)  # (B, H, D)
        h, g = self.norm3(x, c, gamma, beta)
        return x + g * self.mlp(h)  # (B, H, D)


class ActionExpert(nn.Module):
    """v_θ(x_tau, tau, X_t): H action tokens (linear embedding of the noisy chunk + position embedding),
    expert_layers ExpertBlocks with adaRMSNorm time conditioning (pi0.5). forward returns the velocity
    v_t (B, H, d_a) and the final token features x (B, H, D)."""

    def __init__(self, cfg):
        super().__init__()
        D = cfg.d_model
        self.periods = (cfg.time_min_period, cfg.time_max_period)
        self.action_in = nn.Linear(cfg.d_a, D)
        self.pos_emb = nn.Parameter(0.02 * torch.randn(cfg.H, D))
        self.time_mlp_in, self.time_mlp_out = nn.Linear(D, D), nn.Linear(D, D)
        self.blocks = nn.ModuleList(ExpertBlock(cfg) for _ in range(cfg.expert_layers))
        self.final_norm = AdaRMSNorm(D, gated=False)
        self.action_out = nn.Linear(D, cfg.d_a)

    def prefix_kv(self, X_t):
        return [block.prefix_kv(X_t) for block in self.blocks]

    def time_condition(self, tau):
        # pi0.5: sinusoidal embedding of tau -> Linear -> swish -> Linear -> swish
        t = sinusoidal_time_embedding(tau, self.action_in.out_features, *self.periods)  # (B, D)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(t))))  # (B, D)

    def forward(self, x_tau, tau, kv, X_mask, gamma=None, beta=None):
        x = self.action_in(x_tau) + self.pos_emb  # (B, H, D) action tokens x_{t,h}
        c = self.time_condition(tau)  # (B, D)
        for l, block in enumerate(self.blocks):
            g_l = None if gamma is None else gamma[:, :, l]  # (B, H or 1, D)
            b_l = None if beta is None else beta[:, :, l]
            x = block(x, c, kv[l], X_mask, g_l, b_l)
        v_t = self.action_out(self.final_norm(x, c)[0])  # (B, H, d_a)
        return v_t, x


# ----------------------------------------------------------------------------- flow matching
def sample_tau(n, generator=None, device=None):
    """tau ~ Beta(1.5, 1) * 0.999 + 0.001 (pi0/pi0.5). Beta(a, 1) has CDF x^a, so U^(1/a)
    with U ~ U[0, 1) samples it exactly (and honours a torch.Generator)."""
    U = torch.rand(n, generator=generator, device=device)
    return U.pow(1 / 1.5) * 0.999 + 0.001  # (n,) in [0.001, 1]


def flow_interpolate(A, eps, tau):
    """Returns x_tau and the target velocity u_t for chunk A (B, H, d_a), noise eps, tau (B,)."""
    tau = tau[:, None, None]  # (B, 1, 1)
    # pi0/pi0.5 code convention, OPPOSITE of the pi0 paper's notation: tau = 1 is noise, tau = 0 data
    x_tau = tau * eps + (1 - tau) * A  # (B, H, d_a)
    u_t = eps - A  # (B, H, d_a)
    return x_tau, u_t


def flow_loss(v_t, u_t, valid, w=None):
    """L_flow = mean over valid positions (and action dims) of ||v_θ(x_tau, tau, o_t) - u_t||^2; w (B, H)
    weighs each position's term (still divided by the valid count: weights of mean 1 keep the scale)."""
    err = (v_t - u_t).pow(2).mean(-1)  # (B, H)
    err = err if w is None else err * w
    return torch.where(valid, err, torch.zeros_like(err)).sum() / valid.sum().clamp_min(1)


def euler_sample(velocity, eps, num_steps=10):
    """Integrate dx/dtau = velocity(x, tau) from tau = 1 (x = eps ~ N(0, I)) to tau = 0 with
    num_steps Euler steps, dt = -1 / num_steps (pi0: 10 steps, dt = -0.1): x <- x + dt * v."""
    dt = -1.0 / num_steps
    x = eps
    for i in range(num_steps):
        tau = torch.full((x.shape[0],), 1.0 + i * dt, device=x.device, dtype=x.dtype)  # (B,)
        x = x + dt * velocity(x, tau)  # (B, H, d_a)
    return x


# ------------------------------------------------------------- the model: one-pass sampling (Eq. 8), one loss per stage
BASE_PARTS = ("encoder", "expert")  # E + action expert: the same key names in every method


class PhasePlanModel(nn.Module):
    """The base policy (E, action expert) plus the parts its METHOD_TABLE entry owns: planner (Eq. 3),
    plan_cond (Eq. 5-6), the baselines' heads (histogram_parts). E and the expert are built first, so
    they draw the same random numbers and have the same state-dict keys in every method (load_parts);
    the method's parts draw from a fork of the generator, so the global random state after construction
    (hence later noise) is the same for every method."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.method = m = METHODS[cfg.method]
        self.encoder = ObservationEncoder(cfg)
        self.expert = ActionExpert(cfg)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(torch.randint(0, 2**62, ())) + 1)
            self.planner = OrderedPlanner(cfg) if m.planner == "ordered" else None  # Eq. (3)
            self.hist_planner, self.hist_aux = histogram_parts(cfg, m)  # (None, None) for the ordered plan
            self.plan_cond = PlanConditioner(cfg, m.uses_Q) if m.conditions is not None else None  # Eq. (5)-(6)
        self.phase_weights = None  # (K,) stage-2 flow-loss weight per phase (inverse_frequency_weights), or None
        self.box_weight = 0.0  # stage-1 weight of box_loss (train_planner.py --box-weight); 0 = no box supervision

    def plan(self, X_t, X_mask):
        """Eq. (3): Q (B, H, D) and logits W_z Q + b_z (B, H, K) (histogram_film's head: n = 1), or None."""
        planner = self.planner if self.planner is not None else self.hist_planner
        return None if planner is None else planner(X_t, X_mask)

    def plan_modulation(self, batch, X_t, X_mask, plan=None):
        """Eq. (5)-(6): (gamma, beta) (B, H or 1, expert_layers, D), or (None, None) where the plan never
        reaches the actions. plan: the planner's output (Q, logits) computed before, else computed here."""
        if self.plan_cond is None:
            return None, None
        Q, logits = self.plan(X_t, X_mask) if plan is None else plan  # Eq. (3)  (B, H, D), (B, H, K)
        p = plan_input(self.method.plan_input, Q, logits, batch)  # p = softmax(W_z Q + b_z)  (B, H, K)
        return self.plan_cond(Q, p)  # Eq. (5)-(6)

    # -- inference, Eq. (8)
    @torch.no_grad()
    def sample_actions(self, batch, noise=None, cached=True, generator=None, with_plan=False, noise_scale=1.0):
        """Eq. (8): o_t -> (Q_{t,1:H}, p_{t,1:H}) -> A_t (B, H, d_a), num_steps Euler steps from eps ~ N(0, I)
        (or `noise`) times noise_scale: 1 samples the learned distribution (the paper's sampler,
        serve.NOISE_SCALE), below 1 ends nearer its typical chunk, 0 is deterministic. cached: X_t, the
        prefix keys/values and (gamma, beta) once per chunk, else every step redoes all. with_plan: also
        p (B, H, K) from the same pass (histogram_film: (B, 1, K); None without a planner)."""
        s = batch["state"]
        shape = (s.shape[0], self.cfg.H, self.cfg.d_a)
        eps = (
            noise if noise is not None else torch.randn(shape, generator=generator, device=s.device, dtype=s.dtype)
        ) * noise_scale  # (B, H, d_a) eps ~ N(0, noise_scale^2 I)
        p = None
        if cached or with_plan:
            X_t, X_mask = self.encoder(batch)  # once per chunk
            plan = self.plan(X_t, X_mask)  # Eq. (3), once per chunk
            p = plan[1].softmax(-1) if plan is not None else None
        if cached:
            kv = self.expert.prefix_kv(X_t)  # once per chunk
            gamma, beta = self.plan_modulation(batch, X_t, X_mask, plan)  # once per chunk
            velocity = lambda x, tau: self.expert(x, tau, kv, X_mask, gamma, beta)[0]  # noqa: E731
        else:
            velocity = lambda x, tau: self.velocity(batch, x, tau)  # noqa: E731
        A = euler_sample(velocity, eps, self.cfg.num_steps)
        return (A, p) if with_plan else A

    def velocity(self, batch, x_tau, tau):
        """v_θ(x_tau, tau, o_t), recomputing X_t, the prefix keys/values and the plan."""
        X_t, X_mask = self.encoder(batch)
        gamma, beta = self.plan_modulation(batch, X_t, X_mask)
        return self.expert(x_tau, tau, self.expert.prefix_kv(X_t), X_mask, gamma, beta)[0]

    # -- training: one loss per stage, each a dict with "loss" (the total to minimise) and its terms
    def pretrain_loss(self, batch, generator=None):
        """Stage 0, the base policy: L_flow of E and the action expert, no plan; tau and eps come from
        `generator` (the global generator when None)."""
        X_t, X_mask = self.encoder(batch)  # (B, N, D), (B, N)
        A = batch["actions"]  # (B, H, d_a)
        tau = sample_tau(A.shape[0], generator, A.device)  # (B,)
        eps = torch.randn(A.shape, generator=generator, device=A.device, dtype=A.dtype)  # tau, then eps
        x_tau, u_t = flow_interpolate(A, eps, tau)
        v_t = self.expert(x_tau, tau, self.expert.prefix_kv(X_t), X_mask)[0]  # (B, H, d_a)
        L_flow = flow_loss(v_t, u_t, batch["valid"].bool())
        return {"flow": L_flow, "loss": L_flow}

    def stage1_loss(self, batch, generator=None):
        """Stage 1: L_phase (Eq. 4) of the planner on the frozen E. The control's histogram head and
        box-level supervision have their own (extra_stage1_loss, below)."""
        X_t, X_mask = self.prefix(batch)
        if self.planner is None or self.box_weight > 0:
            return extra_stage1_loss(self, batch, X_t, X_mask)
        L_phase = phase_loss(self.planner(X_t, X_mask)[1], batch["phase"], batch["valid"].bool())  # Eq. (4)
        return {"loss": L_phase, "phase": L_phase}

    def stage2_loss(self, batch, generator=None):
        """Stage 2: L_flow of the action expert conditioned on the frozen plan (Eq. 5-7), tau and eps from
        `generator`, plus the method's auxiliary loss (with_auxiliary_loss, below)."""
        X_t, X_mask = self.prefix(batch)
        A = batch["actions"]  # (B, H, d_a)
        tau = sample_tau(A.shape[0], generator, A.device)  # (B,)
        eps = torch.randn(A.shape, generator=generator, device=A.device, dtype=A.dtype)  # tau, then eps
        x_tau, u_t = flow_interpolate(A, eps, tau)
        if "Q" in batch and self.method.reads_frozen_plan:  # frozen_features' cached plan
            plan = (batch["Q"], batch["logits"])
        else:  # Eq. (3); ours_p's planner is not connected
            plan = self.plan(X_t, X_mask) if self.plan_cond is not None else None
        gamma, beta = self.plan_modulation(batch, X_t, X_mask, plan)  # Eq. (5)-(6)
        v_t, x = self.expert(x_tau, tau, self.expert.prefix_kv(X_t), X_mask, gamma, beta)  # Eq. (7) in its norms
        w = position_weights(self.phase_weights, batch["phase"])  # None: every position weighs 1
        out = {"flow": flow_loss(v_t, u_t, batch["valid"].bool(), w)}
        return with_auxiliary_loss(self, out, batch, x, plan)

    def compute_loss(self, batch, stage, generator=None):
        """The loss of a stage: 0 pretrain_loss, 1 stage1_loss, 2 stage2_loss (the trainer's one entry)."""
        return {0: self.pretrain_loss, 1: self.stage1_loss, 2: self.stage2_loss}[stage](batch, generator)

    def prefix(self, batch):
        """X_t (B, N, D) and X_mask (B, N): frozen_features' when the batch carries them (E is
        frozen in stages 1 and 2), else E(o_t)."""
        if "X_t" in batch:
            return batch["X_t"], batch["X_mask"].bool()
        return self.encoder(batch)

    # -- parameter groups, loading and the feature cache
    def trainable_parts(self, stage):
        """Top-level parts trained in a stage: 0 = base pretraining, 1 = planner, 2 = actions."""
        if stage == 0:
            return BASE_PARTS
        if stage == 1:
            return tuple(p for p in ("planner", "hist_planner") if getattr(self, p) is not None)
        parts = ["expert"] + [p for p in ("plan_cond", "hist_aux") if getattr(self, p) is not None]
        return tuple(parts + (["planner"] if self.method.trains_planner_in_stage2 else []))

    def set_stage(self, stage):
        """Freeze everything but trainable_parts(stage); returns the trainable parameters."""
        parts = self.trainable_parts(stage)
        for name, p in self.named_parameters():
            p.requires_grad_(name.split(".")[0] in parts)
        return [p for p in self.parameters() if p.requires_grad]

    def part_state_dict(self, parts=BASE_PARTS):
        return {k: v for k, v in self.state_dict().items() if k.split(".")[0] in parts}

    def load_parts(self, state_dict, parts=BASE_PARTS):
        """Load the named parts (default: E + action expert) from any method's state dict;
        every key of those parts must be present. Other parts keep their values."""
        own = self.part_state_dict(parts)
        missing = sorted(set(own) - set(state_dict))
        if missing:
            raise KeyError(f"{len(missing)} keys missing, e.g. {missing[:3]}")
        self.load_state_dict({k: state_dict[k] for k in own}, strict=False)

    @torch.no_grad()
    def predict_phases(self, batch):
        """Planner distributions p (B, H, K) (histogram_film: the predicted histogram (B, 1, K))."""
        return self.plan(*self.encoder(batch))[1].softmax(-1)

    @torch.no_grad()
    def frozen_features(self, batch, stage):
        """What stays fixed while `stage` trains, for a feature cache: X_t and its mask (E is
        frozen in stages 1 and 2) and, in stage 2 for methods that read a frozen plan, the planner's
        Q and logits (histogram_film: its one-query head). The stage losses read these keys from
        a batch instead of recomputing them."""
        assert stage in (1, 2), "E trains in stage 0: nothing to cache"
        X_t, X_mask = self.encoder(batch)  # (B, N, D), (B, N)
        out = {"X_t": X_t, "X_mask": X_mask}
        if stage == 2 and self.method.reads_frozen_plan:
            out["Q"], out["logits"] = self.plan(X_t, X_mask)  # (B, n, D), (B, n, K)
        return out


# ======================================================================================================================
# What the baselines, the control and the studies add (Sec. 3.2, 4.3): the histogram baseline's head and its KL, the
# histogram-FiLM control's one-query head, the ablations' stand-ins for p, box-level attention supervision,
# inverse-phase-frequency weights, and the method table. The model above calls them (histogram_parts, plan_input,
# extra_stage1_loss, with_auxiliary_loss, position_weights) where its Method or a study's weight asks for them.
# ======================================================================================================================
def histogram_parts(cfg, m):
    """The window-histogram heads of a Method m, each None when m has none: hist_planner, one query
    over X_t predicting the window histogram y (the control, stage 1), and hist_aux, a head on the
    mean-pooled final action-expert tokens predicting y (the histogram baseline, stage 2)."""
    hist_planner = OrderedPlanner(cfg, n_queries=1) if m.planner == "window_histogram" else None
    hist_aux = mlp(cfg.d_model, cfg.d_model, cfg.n_phases) if m.aux_loss == "histogram_kl" else None
    return hist_planner, hist_aux


def plan_input(kind, Q, logits, batch):
    """What stands for p in Eq. (5), Method.plan_input: "p" (and "window_histogram", the control's
    one-query head) the planner's softmax; "argmax_p" its one-hot argmax; "ground_truth" the one-hot
    labels z_{t+h} (needs batch["phase"] at inference too).  (B, n, K)"""
    K = logits.shape[-1]
    if kind == "argmax_p":
        return F.one_hot(logits.argmax(-1), K).to(Q.dtype)  # (B, H, K) one-hot of argmax p
    if kind == "ground_truth":
        z = batch["phase"].clamp(0, K - 1)  # padding labels (e.g. -1) -> 0
        return F.one_hot(z, K).to(Q.dtype)  # (B, H, K) ground-truth phases
    return logits.softmax(-1)  # (B, n, K) p_{t,h}


def phase_histogram(z, valid, n_phases):
    """GuidedVLA window summary y_k = count_k / |V_t| over the valid positions.  (B, K)"""
    onehot = F.one_hot(torch.where(valid, z, torch.zeros_like(z)), n_phases).float()  # (B, H, K)
    return (onehot * valid[..., None]).sum(1) / valid.sum(1, keepdim=True).clamp_min(1)


def kl_loss(y, log_p_hat):
    """KL(y || p_hat) = Σ_k y_k (log y_k - log p_hat_k), batch mean (0 log 0 = 0)."""
    return (torch.xlogy(y, y) - y * log_p_hat).sum(-1).mean()


def box_attention_share(alpha, box_mask):
    """Box-level supervision (paper Sec. 4.3): the share of a query's attention over the head
    image that falls on tokens inside annotated boxes,
        a_{t,h} = sum_{n in M_t} alpha_{t,h,n} / sum_{n in I_head} alpha_{t,h,n},
    alpha (B, H, N) cross-attention (head-image tokens first), box_mask (B, N_v) bool: the N_v
    head-image tokens covered by the frame's boxes (data.box_token_masks). Returns (B, H)."""
    head = alpha[..., : box_mask.shape[1]]  # (B, H, N_v)
    inside = (head * box_mask[:, None, :].to(head.dtype)).sum(-1)  # (B, H)
    return inside / head.sum(-1).clamp_min(1e-12)


def box_loss(alpha, box_mask):
    """L_box = -mean over frames with a box and positions h of log a_{t,h} (box_attention_share):
    pulls the planner queries' attention over the head image into the annotated regions."""
    share = box_attention_share(alpha, box_mask)  # (B, H)
    has_box = box_mask.any(-1)  # (B,)
    if not has_box.any():
        return share.sum() * 0.0
    return -share[has_box].clamp_min(1e-6).log().mean()


def extra_stage1_loss(model, batch, X_t, X_mask):
    """Stage 1 of a PhasePlanModel other than plain L_phase: with box_weight > 0, L_phase +
    box_weight * L_box (box_mask (B, N_v) in the batch); for the control, KL(y || y_hat) of its
    one-query head."""
    valid, z = batch["valid"].bool(), batch["phase"]
    if model.planner is not None:  # box-level supervision
        _, logits, alpha = model.planner(X_t, X_mask, attention=True)
        L_phase, L_box = phase_loss(logits, z, valid), box_loss(alpha, batch["box_mask"].bool())
        return {"loss": L_phase + model.box_weight * L_box, "phase": L_phase, "box": L_box}
    if model.hist_planner is not None:
        y = phase_histogram(z, valid, model.cfg.n_phases)  # (B, K)
        L_hist = kl_loss(y, model.hist_planner(X_t, X_mask)[1][:, 0].log_softmax(-1))
        return {"loss": L_hist, "hist": L_hist}
    raise ValueError(f"method {model.method.name!r} has no stage 1")


def with_auxiliary_loss(model, out, batch, x, plan):
    """out ({"flow": L_flow}) with the method's auxiliary stage-2 loss (Method.aux_loss) and "loss":
    "histogram_kl" adds hist_weight * KL(y || p_hat), p_hat from hist_aux on the final action tokens
    x (B, H, D) mean-pooled over valid positions; "phase" adds phase_weight * L_phase (Eq. 4) of the
    planner that keeps training (plan = its (Q, logits))."""
    m, cfg, loss = model.method, model.cfg, out["flow"]
    valid, z = batch["valid"].bool(), batch["phase"]
    if m.aux_loss == "histogram_kl":
        w = valid[..., None].to(x.dtype)  # (B, H, 1)
        pooled = (x * w).sum(1) / w.sum(1).clamp_min(1)  # (B, D) mean over valid tokens
        y = phase_histogram(z, valid, cfg.n_phases)  # (B, K)
        out["hist"] = kl_loss(y, model.hist_aux(pooled).log_softmax(-1))
        loss = loss + cfg.hist_weight * out["hist"]
    if m.aux_loss == "phase":
        out["phase"] = phase_loss(plan[1], z, valid)  # Eq. (4)
        loss = loss + cfg.phase_weight * out["phase"]
    out["loss"] = loss
    return out


def inverse_frequency_weights(counts) -> torch.Tensor:
    """Inverse-phase-frequency weights (paper Sec. 4.3): w_k = (1 / f_k) / K', f_k = counts_k / sum(counts)
    the share of valid training positions labelled k, K' the number of phases present (absent
    phases get 0). Then sum_k f_k w_k = 1: the mean weight over the training positions is 1."""
    counts = torch.as_tensor(counts, dtype=torch.float64)
    f = counts / counts.sum()
    present = f > 0
    w = torch.zeros_like(f)
    w[present] = 1.0 / (f[present] * present.sum())
    return w.float()


def position_weights(phase_weights, z):
    """Each position's stage-2 flow-loss weight w_{z_{t+h}} (B, H) from per-phase weights (K,)
    (PhasePlanModel.phase_weights), or None without them."""
    if phase_weights is None:
        return None
    return phase_weights.to(z.device)[z.clamp_min(0)]  # (B, H); padding labels (-1) read phase 0


# ----------------------------------------------------------------------------- the method table
AUX_WEIGHTS = {"histogram_kl": "hist_weight", "phase": "phase_weight"}  # auxiliary loss -> its ModelConfig weight
KNOB_VALUES = (0.1, 0.3, 1.0, 3.0)  # the one sweep every method with an extra knob gets (reproduce.py --study knobs)


@dataclass(frozen=True)
class Method:
    """What a compared method has and does. The one place that knows methods by name: the
    model, the stages, evaluation and execution read these fields, never a method's name.

    planner         the stage-1 part it owns: "ordered" (H queries, Eq. 3), "window_histogram" (one
                    query predicting the window's phase histogram) or None
    conditions      how stage 2 feeds the plan to the action expert: "per_position" (token h
                    gets its own (gamma, beta), Eq. 5-7), "global" (one (gamma, beta) for every
                    token) or None (the plan never reaches the actions)
    plan_input      what stands for p in Eq. (5): "p" (the planner's softmax), "argmax_p"
                    (its one-hot argmax), "ground_truth" (one-hot z_{t+h}: needs labels at
                    inference) or "window_histogram" (the predicted window histogram)
    uses_Q          W_Q Q_{t,h} enters e_{t,h} (Eq. 5); else e = W_P E_z^T p only
    planner_frozen  the planner stays fixed in stage 2 (False: L_flow + L_phase train it)
    aux_loss        stage-2 loss added to L_flow: "histogram_kl" (hist_weight * KL(y || p_hat)
                    from pooled action tokens), "phase" (phase_weight * L_phase) or None
    planner_run     (stage-1 run folder, train_planner.py --method) of the planner it reads
    group           where the report lists it: "table1", "ablation" or "control"
    title           its row name
    paper           the paper's Table 1 numbers (joint MAE, cross-phase MAE, hand accuracy),
                    or what Sec. 4.3 says about the ablation relative to the proposed method
    identical_to    a method whose actions it must reproduce bit for bit (Ours-P: Original)
    proposed        the paper's method: the reference of every comparison"""

    name: str
    title: str
    group: str
    planner: str | None = None
    conditions: str | None = None
    plan_input: str | None = None
    uses_Q: bool = False
    planner_frozen: bool = True
    aux_loss: str | None = None
    planner_run: tuple | None = None
    paper: tuple | str = ()
    identical_to: str | None = None
    proposed: bool = False

    @property
    def knob(self) -> str | None:
        """The ModelConfig field weighting the auxiliary loss: the method's one extra knob (swept)."""
        return AUX_WEIGHTS.get(self.aux_loss)

    @property
    def trains_planner_in_stage2(self):
        return self.planner is not None and not self.planner_frozen

    @property
    def reads_frozen_plan(self):
        """Stage 2 conditions on a planner that does not change: its output can be cached."""
        return self.conditions is not None and self.planner_frozen

    @property
    def needs_ground_truth(self):
        return self.plan_input == "ground_truth"


ORDERED, HISTOGRAM = ("planner", "phaseplan"), ("planner_histogram", "histogram_film")
METHOD_TABLE = (
    Method("original", "Original", "table1", paper=(0.044653, 0.051292, 0.90394)),
    Method(
        "histogram", "Future-skill histogram", "table1", aux_loss="histogram_kl", paper=(0.039619, 0.046721, 0.91864)
    ),
    Method(
        "ours_p",
        "Ours-P",
        "table1",
        planner="ordered",
        planner_run=ORDERED,
        identical_to="original",
        paper=(0.044653, 0.051292, 0.90394),
    ),
    Method(
        "phaseplan",
        "PhasePlan",
        "table1",
        planner="ordered",
        conditions="per_position",
        plan_input="p",
        uses_Q=True,
        planner_run=ORDERED,
        paper=(0.034605, 0.041318, 0.93162),
        proposed=True,
    ),
    Method(
        "phase_id",
        "Phase ID only",
        "ablation",
        planner="ordered",
        conditions="per_position",
        plan_input="argmax_p",
        planner_run=ORDERED,
        paper="higher joint error (Q adds information beyond p)",
    ),
    Method(
        "unfrozen",
        "Unfrozen planner",
        "ablation",
        planner="ordered",
        conditions="per_position",
        plan_input="p",
        uses_Q=True,
        planner_frozen=False,
        aux_loss="phase",
        planner_run=ORDERED,
        paper="slightly higher joint error",
    ),
    Method(
        "oracle",
        "Oracle phases",
        "ablation",
        planner="ordered",
        conditions="per_position",
        plan_input="ground_truth",
        uses_Q=True,
        planner_run=ORDERED,
        paper="lower error (upper bound); largest gap on RELEASE hand",
    ),
    Method(
        "histogram_film",
        "Histogram FiLM (control)",
        "control",
        planner="window_histogram",
        conditions="global",
        plan_input="window_histogram",
        planner_run=HISTOGRAM,
        paper="not in the paper (the histogram as one global modulation)",
    ),
)
METHODS = {m.name: m for m in METHOD_TABLE}  # name -> Method, table order
PROPOSED = next(m.name for m in METHOD_TABLE if m.proposed)


def method_table_markdown() -> str:
    """The README's method list, generated from METHOD_TABLE (a test keeps the README in step)."""
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    rows = [
        "| `--method` | row | planner (stage 1) | conditions the actions | with Q | planner in stage 2 "
        "| auxiliary loss |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in METHOD_TABLE:
        cond = (
            "no" if m.conditions is None else f"{m.conditions.replace('_', ' ')}, from {m.plan_input.replace('_', ' ')}"
        )
        frozen = "—" if m.planner is None else ("frozen" if m.planner_frozen else "trained")
        rows.append(
            f"| `{m.name}` | {m.title} | {m.planner or '—'} | {cond} | {yes(m.uses_Q)} | {frozen} "
            f"| {m.aux_loss or '—'} |"
        )
    return "\n".join(rows)


def random_batch(cfg, batch_size=2, generator=None):
    """A batch in the model's input layout filled with random values (tests, benchmarks).
    Sample 0 ends mid-chunk (positions H/2.. invalid); sample 1 has a short instruction."""
    g, B, S = generator, batch_size, cfg.image_size
    texts = ["pick the red package from the conveyor and place it in the blue basket", "pick the red package"]
    tokens, token_mask = tokenize([texts[b % 2] for b in range(B)], cfg.vocab, cfg.max_tokens)
    valid = torch.ones(B, cfg.H, dtype=torch.bool)
    valid[0, cfg.H // 2 :] = False
    return {
        "head": torch.rand(B, 3, S, S, generator=g) * 2 - 1,
        "wrist": torch.rand(B, 3, S, S, generator=g) * 2 - 1,
        "state": torch.rand(B, cfg.d_s, generator=g) * 2 - 1,
        "tokens": tokens,
        "token_mask": token_mask,
        "actions": torch.rand(B, cfg.H, cfg.d_a, generator=g) * 2 - 1,
        "phase": torch.randint(0, cfg.n_phases, (B, cfg.H), generator=g),
        "valid": valid,
    }
