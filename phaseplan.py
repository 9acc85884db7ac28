"""PhasePlan model (paper Sec. 2.2-2.4, Eq. 1-8): observation encoder E, ordered future-phase planner,
plan-conditioned flow-matching action expert, on a small pi0.5-style base policy (observation prefix
E(o_t), an action expert with adaRMSNorm time conditioning, pi0/pi0.5's flow-matching conventions).
It reads in the paper's order; a marked section after the model holds what the baselines and
ablations of Sec. 3.2 and 4.3 add, and METHOD_TABLE, the one place a method is described.

Usage:
    model = PhasePlanModel(make_config("tiny", method="phaseplan"))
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
    flow matching (pi0/pi0.5)                          sample_tau, flow_interpolate, flow_loss, euler_sample
    Sec. 4.3 box-level supervision                     box_attention_share, box_loss
    Sec. 4.3 inverse-phase-frequency weights           inverse_frequency_weights, position_weights

Batch (dict of tensors): "head", "wrist" (B, 3, S, S) in [-1, 1]; "state" (B, d_s) and "actions"
(B, H, d_a) normalized; "tokens" (B, L) long and "token_mask" (B, L) bool (tokenize); "phase" (B, H)
long, the labels z_{t+h}; "valid" (B, H) bool, False past the episode end; "head_past" (B, 3, S, S), the head
view ModelConfig.history frames earlier, which the belt-speed estimator alone reads; in training, "speed" (B,)
the belt speed measured from the boxes (data.belt_speed). The belt speed the expert reads (expert_prefix,
SpeedEstimator) is beyond the paper's o_t: one frame shows no motion of the belt.

Stages (set_stage; compute_loss(batch, stage)): 0 pretrain_loss, the base (E + expert, L_flow, no plan);
1 stage1_loss, the planner (L_phase); 2 stage2_loss, the actions (L_flow + auxiliary loss); E frozen in 1, 2;
SPEED_STAGE speed_loss, the belt-speed estimator alone.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

import data

# ----------------------------------------------------------------------------- the config
PROPRIO = ("joints+hand", "hand")  # ModelConfig.proprio: the state E reads (the state's last entry is the hand)
PAD, UNK = "<pad>", "<unk>"
# the instruction words: the task's, then the pretraining mixture's (conveyor.MIXTURE), appended after them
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
    H: int = data.H  # action-chunk length = number of phase queries u_1..u_H
    n_phases: int = 4  # |Z|: WAIT, ACT, RELEASE, RETURN_HOME (data.PHASES)
    vocab: tuple = VOCAB  # instruction word vocabulary (index 0 <pad>, 1 <unk>)
    max_tokens: int = 16  # instruction length L (tokenize's max_len)
    d_model: int = 96  # width of the encoder, planner, plan path and action expert
    n_heads: int = 4  # attention heads in every attention layer
    mlp_ratio: int = 4  # MLP hidden width = mlp_ratio * d_model
    cnn_channels: int = 32  # channels of the image CNN's hidden convolutions
    cnn_downsample: int = 4  # stride-2 convs; tokens per view = (S / 2**cnn_downsample)**2
    enc_layers: int = 2  # transformer layers of E over [image, state, word] tokens
    proprio: str = "joints+hand"  # PROPRIO: what E reads of the state; "hand": the hand closure alone (joints zeroed)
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
    history: int = 20  # frames back of the earlier head view the belt-speed estimator reads (2 s at 10 Hz)
    # the belt speed s the expert reads (expert_prefix), in head-view widths per second (data.belt_speed),
    # normalized (v - speed_mean) / speed_std by the conveyor world's belt speeds; a stopped belt is v = 0
    speed_mean: float = 0.045
    speed_std: float = 0.0074
    speed_noise: float = 0.46  # std of the noise on the normalized training speed: about the estimator's error

    def __post_init__(self):
        assert self.method in METHODS, f"unknown method {self.method!r}"
        assert self.planner_queries in ("independent", "interactive"), self.planner_queries
        assert self.planner_inputs in ("full", "state_language"), self.planner_inputs
        assert self.proprio in PROPRIO, self.proprio
        assert self.history >= 1 and self.speed_std > 0, (self.history, self.speed_std)
        assert self.image_size % 2**self.cnn_downsample == 0 and self.d_model % (2 * self.n_heads) == 0


PRESETS = {
    # tests: a few seconds on a CPU (the datasets' 64x64 images, 16 tokens per view)
    "tiny": dict(
        cnn_channels=8,
        max_tokens=8,
        d_model=32,
        n_heads=2,
        mlp_ratio=2,
        enc_layers=1,
        planner_layers=1,
        expert_layers=2,
    ),
    # the main job: minutes on a 2-core CPU. E reads the hand closure alone of the state: with the joints it keyed
    # the grasp on the arm's place, not on the package in the wrist view
    "default": dict(proprio="hand"),
    # paper scale (GPU): larger images and widths
    "paper": dict(
        image_size=224,
        cnn_channels=64,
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
    """Multi-head attention; kv(y) projects a fixed context (the prefix X_t) once, for reuse."""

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
    """Lower-case words of a string (B = 1) or a list of strings -> indices in `vocab` (<unk> if unknown),
    cut or padded with <pad> to max_len: ids (B, max_len) long, mask (B, max_len) bool (True = a word)."""
    texts = [text] if isinstance(text, str) else list(text)
    index = {w: i for i, w in enumerate(vocab)}
    ids = torch.full((len(texts), max_len), index[PAD], dtype=torch.long)
    for b, t in enumerate(texts):
        words = re.findall(r"[a-z0-9]+", t.lower())[:max_len]
        ids[b, : len(words)] = torch.tensor([index.get(w, index[UNK]) for w in words], dtype=torch.long)
    return ids, ids != index[PAD]


class ObservationEncoder(nn.Module):
    """E(o_t) -> X_t (Eq. 1): head and wrist image tokens (one small CNN + position and view embeddings), a state
    token, word tokens, enc_layers transformer layers; X_t (B, N, D), mask (B, N), N = n_image_tokens + 1 + L."""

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
        # "state_language": the images are masked out of every attention, or E would leak them to the planner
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
    """Cross-attention to X_t, then an MLP; interactive queries also attend to each other (else Q_{t,h}(u_h, X_t))."""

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
    """Eq. (3): Q_{t,h} = P_{θ_P}(u_h, X_t), p_{t,h} = softmax(W_z Q_{t,h} + b_z); n = H queries (the control: 1)."""

    def __init__(self, cfg, n_queries=None):
        super().__init__()
        n = cfg.H if n_queries is None else n_queries
        self.u = nn.Parameter(0.02 * torch.randn(n, cfg.d_model))  # (n, D) learnable phase queries
        self.layers = nn.ModuleList(PlannerLayer(cfg) for _ in range(cfg.planner_layers))
        self.norm = nn.RMSNorm(cfg.d_model, eps=1e-6)
        self.W_z = nn.Linear(cfg.d_model, cfg.n_phases)  # W_z, b_z
        self.skip = n_image_tokens(cfg) if cfg.planner_inputs == "state_language" else 0

    def forward(self, X_t, X_mask, attention=False):
        """With `attention`, also alpha (B, H, N): each query's cross-attention over X_t, mean over heads, layers."""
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
    """Eq. (5)-(6): plan features e (B, n, D) and (gamma, beta) = f_M(e), each (B, n, expert_layers, D)."""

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
        return self.W_Q(Q) + self.W_P(e_bar)  # Eq. (5): e_{t,h} = W_Q Q_{t,h} + W_P E_z^T p_{t,h}  (B, n, D)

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
    """pi0.5's adaRMSNorm, (scale, shift, gate) = Linear(c) of the time condition, zero-initialised, + (gamma, beta)."""

    def __init__(self, D, gated=True):
        super().__init__()
        self.n = 3 if gated else 2
        self.mod = nn.Linear(D, self.n * D)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, x, c, gamma=None, beta=None):
        return self.modulated(x, self.modulation(c), gamma, beta)

    def modulation(self, c):
        """(scale, shift[, gate]) of the time condition c (B, D): (B, 1, D) each."""
        return self.mod(c)[:, None].chunk(self.n, -1)

    def modulated(self, x, modulation, gamma=None, beta=None):
        """Eq. (7) with a modulation(c) computed before (sampling: once per Euler step for every chunk)."""
        scale, shift, *gate = modulation  # (B, 1, D) each
        if gamma is not None:  # per position h (or global)
            scale, shift = scale + gamma, shift + beta  # (B, H, D)
        return modulate(x, scale, shift), (gate[0] if gate else None)  # Eq. (7)


class ExpertBlock(nn.Module):
    """[self-attention over the chunk, cross-attention to X_t, MLP], each behind an adaRMSNorm and a gate."""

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

    def forward(self, x, c, kv, X_mask, gamma=None, beta=None, modulations=None):
        """modulations: the three norms' modulation(c), computed before (sampling), else computed here from c."""
        m1, m2, m3 = modulations or (None, None, None)
        h, g = self.norm1.modulated(x, m1 or self.norm1.modulation(c), gamma, beta)
        x = x + g * self.self_attn(h, self.self_attn.kv(h))  # (B, H, D)
        h, g = self.norm2.modulated(x, m2 or self.norm2.modulation(c), gamma, beta)
        x = x + g * self.cross_attn(h, kv, X_mask)  # (B, H, D)
        h, g = self.norm3.modulated(x, m3 or self.norm3.modulation(c), gamma, beta)
        return x + g * self.mlp(h)  # (B, H, D)


class ActionExpert(nn.Module):
    """v_θ(x_tau, tau, X_t): H action tokens (the noisy chunk embedded + position embedding) through
    expert_layers ExpertBlocks; forward returns v_t (B, H, d_a) and the final token features x (B, H, D)."""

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

    def time_modulations(self, tau) -> list:
        """Every norm's modulation of the time condition of tau (B,): per block its three, then the
        final norm's. They depend on tau alone, so sampling computes each Euler step's once."""
        c = self.time_condition(tau)  # (B, D)
        blocks = [tuple(norm.modulation(c) for norm in (b.norm1, b.norm2, b.norm3)) for b in self.blocks]
        return blocks + [self.final_norm.modulation(c)]

    def forward(self, x_tau, tau, kv, X_mask, gamma=None, beta=None, modulations=None, x_speed=None):
        """modulations: time_modulations(tau), computed before (sampling), else computed here from tau;
        x_speed: (B, H, D) the belt speed's term of each action token (PhasePlanModel.expert_prefix), or None."""
        x = self.action_in(x_tau) + self.pos_emb  # (B, H, D) action tokens x_{t,h}
        x = x if x_speed is None else x + x_speed
        c = self.time_condition(tau) if modulations is None else None  # (B, D)
        for l, block in enumerate(self.blocks):
            g_l = None if gamma is None else gamma[:, :, l]  # (B, H or 1, D)
            b_l = None if beta is None else beta[:, :, l]
            x = block(x, c, kv[l], X_mask, g_l, b_l, None if modulations is None else modulations[l])
        final = self.final_norm.modulation(c) if modulations is None else modulations[-1]
        v_t = self.action_out(self.final_norm.modulated(x, final)[0])  # (B, H, d_a)
        return v_t, x


# ----------------------------------------------------------------------------- the belt speed (beyond the paper)
class SpeedEstimator(nn.Module):
    """s_hat: the normalized belt speed from the head views at t and t - history, a small CNN over both frames
    and their difference (E encodes o_t alone, one frame, which shows no motion). speed.py fits it to the
    speed measured from the boxes (data.belt_speed); it is frozen in every other stage."""

    def __init__(self, cfg):
        super().__init__()
        c, side = cfg.cnn_channels, cfg.image_size // 16
        convs = [(9, c, 1), (c, c, 2), (c, 2 * c, 2), (2 * c, 2 * c, 2), (2 * c, 2 * c, 2)]  # (in, out, stride)
        layers = [m for i, o, st in convs for m in (nn.Conv2d(i, o, 3, st, 1), nn.GELU())]
        self.net = nn.Sequential(*layers, nn.Flatten(), nn.Linear(2 * c * side * side, 2 * c), nn.GELU())
        self.out = nn.Linear(2 * c, 1)

    def forward(self, head, head_past):
        """head, head_past (B, 3, S, S) in [-1, 1] -> s_hat (B,)."""
        x = torch.cat([head, head_past, head - head_past], 1)  # (B, 9, S, S)
        return self.out(self.net(x))[:, 0]


# ----------------------------------------------------------------------------- flow matching
def sample_tau(n, generator=None, device=None):
    """tau ~ Beta(1.5, 1) * 0.999 + 0.001 (pi0/pi0.5); Beta(a, 1) has CDF x^a, so U^(1/a), U ~ U[0, 1)."""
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
    """L_flow = mean over valid positions and action dims of ||v_θ(x_tau, tau, o_t) - u_t||^2, w (B, H)-weighted."""
    err = (v_t - u_t).pow(2).mean(-1)  # (B, H)
    err = err if w is None else err * w
    return torch.where(valid, err, torch.zeros_like(err)).sum() / valid.sum().clamp_min(1)


def euler_sample(velocity, eps, num_steps=10):
    """dx/dtau = velocity(x, tau) from tau = 1 (x = eps) to tau = 0 in num_steps Euler steps: x <- x + dt * v."""
    dt = -1.0 / num_steps
    x = eps
    for i in range(num_steps):
        tau = torch.full((x.shape[0],), 1.0 + i * dt, device=x.device, dtype=x.dtype)  # (B,)
        x = x + dt * velocity(x, tau)  # (B, H, d_a)
    return x


# ------------------------------------------------------------- the model: one-pass sampling (Eq. 8), one loss per stage
BASE_PARTS = ("encoder", "expert", "speed_tok", "speed_x")  # E + action expert (with how it reads the speed)
SPEED_PARTS = ("speed_est",)  # the belt-speed estimator, fitted by speed.py
SPEED_STAGE = 3  # speed.py's stage: the estimator alone


class PhasePlanModel(nn.Module):
    """The base policy (E, action expert) plus its METHOD_TABLE entry's parts (planner, plan_cond, histogram heads),
    drawn from a fork of the generator: E, the expert and the random state after it are the same in every method."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.method = m = METHODS[cfg.method]
        self.encoder = ObservationEncoder(cfg)
        self.expert = ActionExpert(cfg)
        # the belt speed s: one prefix token W_s s, and a term per action token (zero at the start)
        self.speed_tok = nn.Linear(1, cfg.d_model)
        self.speed_x = nn.Linear(1, cfg.H * cfg.d_model)
        nn.init.zeros_(self.speed_x.weight), nn.init.zeros_(self.speed_x.bias)
        self.speed_est = SpeedEstimator(cfg)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(torch.randint(0, 2**62, ())) + 1)
            self.planner = OrderedPlanner(cfg) if m.planner == "ordered" else None  # Eq. (3)
            self.hist_planner, self.hist_aux = histogram_parts(cfg, m)  # (None, None) for the ordered plan
            self.plan_cond = PlanConditioner(cfg, m.uses_Q) if m.conditions is not None else None  # Eq. (5)-(6)
        self.phase_weights = None  # (K,) stage-2 flow-loss weight per phase (inverse_frequency_weights), or None
        self.box_weight = 0.0  # stage-1 weight of box_loss (train_planner.py --box-weight); 0 = no box supervision

    def belt_speed(self, batch, generator=None):
        """s (B,), the normalized belt speed: in training the batch's "speed" measured from the boxes (plus
        N(0, speed_noise^2) while gradients flow, the estimator's error); else the estimator's s_hat of the
        head views at t and t - history ("speed_hat" when the feature cache holds it)."""
        if "speed" in batch:
            s = (batch["speed"] - self.cfg.speed_mean) / self.cfg.speed_std  # (B,)
            if torch.is_grad_enabled():  # the noise from `generator`, after the loss's tau and eps
                s = s + self.cfg.speed_noise * torch.randn(s.shape, generator=generator, device=s.device, dtype=s.dtype)
            return s
        if "speed_hat" in batch:
            return batch["speed_hat"]
        return self.speed_est(batch["head"], batch["head_past"])  # (B,)

    def expert_prefix(self, batch, X_t, X_mask, generator=None):
        """What the expert reads beside the plan: X_t and the speed token W_s s (B, N + 1, D) with their mask,
        and the speed's term of each action token (B, H, D)."""
        s = self.belt_speed(batch, generator)[:, None].to(X_t.dtype)  # (B, 1)
        tok = self.speed_tok(s)[:, None]  # (B, 1, D)
        ones = torch.ones(tok.shape[:2], dtype=torch.bool, device=X_t.device)
        x_speed = self.speed_x(s).unflatten(-1, (self.cfg.H, -1))  # (B, H, D)
        return torch.cat([X_t, tok], 1), torch.cat([X_mask, ones], 1), x_speed

    def plan(self, X_t, X_mask):
        """Eq. (3): Q (B, H, D) and logits W_z Q + b_z (B, H, K) (histogram_film's head: n = 1), or None."""
        planner = self.planner if self.planner is not None else self.hist_planner
        return None if planner is None else planner(X_t, X_mask)

    def plan_modulation(self, batch, X_t, X_mask, plan=None, p=None):
        """Eq. (5)-(6): (gamma, beta) (B, n, expert_layers, D) or (None, None); plan: (Q, logits) if computed;
        p: (B, H, K) another plan in place of the method's plan_input (diagnose_plan.py), or None."""
        if self.plan_cond is None:
            return None, None
        Q, logits = self.plan(X_t, X_mask) if plan is None else plan  # Eq. (3)  (B, H, D), (B, H, K)
        if p is None:
            p = plan_input(self.method.plan_input, Q, logits, batch)  # p = softmax(W_z Q + b_z)  (B, H, K)
        return self.plan_cond(Q, p)  # Eq. (5)-(6)

    # -- inference, Eq. (8)
    @torch.no_grad()
    def sample_actions(
        self, batch, noise=None, cached=True, generator=None, with_plan=False, noise_scale=1.0, plan_p=None
    ):
        """Eq. (8): o_t -> (Q_{t,1:H}, p_{t,1:H}) -> A_t (B, H, d_a), Euler steps from eps ~ N(0, I) (or `noise`)
        times noise_scale (1: the paper's sampler, 0: deterministic). cached: X_t, the prefix keys/values and
        (gamma, beta) once per chunk, else every step. with_plan: also p (B, n, K) from the same pass, or None.
        plan_p: (B, H, K) a plan that conditions the expert in place of its own (cached path; diagnostics)."""
        assert plan_p is None or cached, "plan_p conditions the cached path only"
        s = batch["state"]  # (B, d_s)
        if noise is None:
            noise = torch.randn((len(s), self.cfg.H, self.cfg.d_a), generator=generator, device=s.device, dtype=s.dtype)
        eps = noise * noise_scale  # (B, H, d_a) eps ~ N(0, noise_scale^2 I)
        p = None
        if cached or with_plan:
            X_t, X_mask = self.encoder(batch)  # once per chunk
            plan = self.plan(X_t, X_mask)  # Eq. (3), once per chunk
            p = plan[1].softmax(-1) if plan is not None else None
        if cached:
            gamma, beta = self.plan_modulation(batch, X_t, X_mask, plan, plan_p)  # once per chunk
            X_e, M_e, x_s = self.expert_prefix(batch, X_t, X_mask)
            kv = self.expert.prefix_kv(X_e)  # once per chunk
            steps = iter(self.time_modulations(eps))  # once per batch size: euler_sample's taus are fixed
            velocity = lambda x, tau: self.expert(x, tau, kv, M_e, gamma, beta, next(steps), x_s)[0]  # noqa: E731
        else:
            velocity = lambda x, tau: self.velocity(batch, x, tau)  # noqa: E731
        A = euler_sample(velocity, eps, self.cfg.num_steps)
        return (A, p) if with_plan else A

    def time_modulations(self, eps) -> list:
        """ActionExpert.time_modulations of each of euler_sample's taus for a batch like eps (B, H, d_a),
        kept between calls while the batch size, device, dtype and the expert's time weights stay the same."""
        B, dt, n = eps.shape[0], -1.0 / self.cfg.num_steps, self.cfg.num_steps
        if not hasattr(self, "_time_weights"):  # the expert's time MLP and adaRMSNorm weights
            self._time_weights = [
                p for name, p in self.expert.named_parameters() if "time_mlp" in name or ".mod." in name
            ]
        key = (B, eps.device, eps.dtype, n, *((p.data_ptr(), p._version) for p in self._time_weights))
        if getattr(self, "_time_cache", (None,))[0] != key:
            taus = [torch.full((B,), 1.0 + i * dt, device=eps.device, dtype=eps.dtype) for i in range(n)]  # (B,)
            self._time_cache = key, [self.expert.time_modulations(tau) for tau in taus]
        return self._time_cache[1]

    def velocity(self, batch, x_tau, tau):
        """v_θ(x_tau, tau, o_t), recomputing X_t, the prefix keys/values and the plan."""
        X_t, X_mask = self.encoder(batch)
        gamma, beta = self.plan_modulation(batch, X_t, X_mask)
        X_e, M_e, x_s = self.expert_prefix(batch, X_t, X_mask)
        return self.expert(x_tau, tau, self.expert.prefix_kv(X_e), M_e, gamma, beta, x_speed=x_s)[0]

    # -- training: one loss per stage, each a dict with "loss" (the total to minimise) and its terms
    def pretrain_loss(self, batch, generator=None):
        """Stage 0, the base policy: L_flow of E and the action expert, no plan; tau and eps from `generator`."""
        X_t, X_mask = self.encoder(batch)  # (B, N, D), (B, N)
        A = batch["actions"]  # (B, H, d_a)
        tau = sample_tau(A.shape[0], generator, A.device)  # (B,)
        eps = torch.randn(A.shape, generator=generator, device=A.device, dtype=A.dtype)  # tau, then eps
        x_tau, u_t = flow_interpolate(A, eps, tau)
        X_e, M_e, x_s = self.expert_prefix(batch, X_t, X_mask, generator)  # X_t and the belt speed
        v_t = self.expert(x_tau, tau, self.expert.prefix_kv(X_e), M_e, x_speed=x_s)[0]  # (B, H, d_a)
        L_flow = flow_loss(v_t, u_t, batch["valid"].bool())
        return {"flow": L_flow, "loss": L_flow}

    def stage1_loss(self, batch, generator=None):
        """Stage 1: L_phase (Eq. 4) of the planner on the frozen E (else extra_stage1_loss, below)."""
        X_t, X_mask = self.prefix(batch)
        if self.planner is None or self.box_weight > 0:
            return extra_stage1_loss(self, batch, X_t, X_mask)
        L_phase = phase_loss(self.planner(X_t, X_mask)[1], batch["phase"], batch["valid"].bool())  # Eq. (4)
        return {"loss": L_phase, "phase": L_phase}

    def stage2_loss(self, batch, generator=None):
        """Stage 2: L_flow of the expert conditioned on the frozen plan (Eq. 5-7), + the method's auxiliary loss."""
        X_t, X_mask = self.prefix(batch)
        A = batch["actions"]  # (B, H, d_a)
        tau = sample_tau(A.shape[0], generator, A.device)  # (B,)
        eps = torch.randn(A.shape, generator=generator, device=A.device, dtype=A.dtype)  # tau, then eps
        x_tau, u_t = flow_interpolate(A, eps, tau)
        if "Q" in batch and self.method.reads_frozen_plan:  # frozen_features' cached plan
            plan = (batch["Q"], batch["logits"])
        else:  # Eq. (3); ours_p's planner is not connected
            plan = self.plan(X_t, X_mask) if self.plan_cond is not None else None
        p = None  # teacher forcing: stage 2 conditions on train_plan_input, inference on plan_input
        if self.method.train_plan_input is not None and plan is not None:
            p = plan_input(self.method.train_plan_input, *plan, batch)  # (B, H, K)
        gamma, beta = self.plan_modulation(batch, X_t, X_mask, plan, p)  # Eq. (5)-(6)
        X_e, M_e, x_s = self.expert_prefix(batch, X_t, X_mask, generator)
        v_t, x = self.expert(x_tau, tau, self.expert.prefix_kv(X_e), M_e, gamma, beta, x_speed=x_s)  # Eq. (7)
        w = position_weights(self.phase_weights, batch["phase"])  # None: every position weighs 1
        out = {"flow": flow_loss(v_t, u_t, batch["valid"].bool(), w)}
        return with_auxiliary_loss(self, out, batch, x, plan)

    def speed_loss(self, batch, generator=None):
        """The speed estimator (speed.py): squared error of s_hat against the boxes' normalized speed."""
        s = (batch["speed"] - self.cfg.speed_mean) / self.cfg.speed_std  # (B,)
        L_speed = ((self.speed_est(batch["head"], batch["head_past"]) - s) ** 2).mean()
        return {"loss": L_speed, "speed": L_speed}

    def compute_loss(self, batch, stage, generator=None):
        """The loss of a stage (the trainer's one entry): 0 pretrain_loss, 1 stage1_loss, 2 stage2_loss, and
        SPEED_STAGE speed_loss."""
        losses = {0: self.pretrain_loss, 1: self.stage1_loss, 2: self.stage2_loss, SPEED_STAGE: self.speed_loss}
        return losses[stage](batch, generator)

    def prefix(self, batch):
        """X_t (B, N, D) and X_mask (B, N): the cached frozen_features if the batch has them, else E(o_t)."""
        if "X_t" in batch:
            return batch["X_t"], batch["X_mask"].bool()
        return self.encoder(batch)

    # -- parameter groups, loading and the feature cache
    def trainable_parts(self, stage):
        """Top-level parts trained in a stage: 0 = base pretraining, 1 = planner, 2 = actions, SPEED_STAGE."""
        if stage == 0:
            return BASE_PARTS
        if stage == SPEED_STAGE:
            return SPEED_PARTS
        if stage == 1:
            return tuple(p for p in ("planner", "hist_planner") if getattr(self, p) is not None)
        parts = ["expert", "speed_tok", "speed_x"]
        parts += [p for p in ("plan_cond", "hist_aux") if getattr(self, p) is not None]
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
        """Load the named parts (default: E + action expert) from any method's state dict, every key present."""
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
        """The feature cache of `stage`: X_t, X_mask and, in stage 2 with a frozen plan, its Q and logits."""
        assert stage in (1, 2), "E trains in stage 0: nothing to cache"
        X_t, X_mask = self.encoder(batch)  # (B, N, D), (B, N)
        out = {"X_t": X_t, "X_mask": X_mask}
        if stage == 2:  # the belt speed the expert reads outside training (belt_speed)
            out["speed_hat"] = self.speed_est(batch["head"], batch["head_past"])  # (B,)
        if stage == 2 and self.method.reads_frozen_plan:
            out["Q"], out["logits"] = self.plan(X_t, X_mask)  # (B, n, D), (B, n, K)
        return out


# ======================================================================================================================
# What the baselines, the control and the studies add (Sec. 3.2, 4.3), and the method table.
# ======================================================================================================================
def histogram_parts(cfg, m):
    """Method m's histogram heads or None: the control's one-query hist_planner, the baseline's hist_aux."""
    hist_planner = OrderedPlanner(cfg, n_queries=1) if m.planner == "window_histogram" else None
    hist_aux = mlp(cfg.d_model, cfg.d_model, cfg.n_phases) if m.aux_loss == "histogram_kl" else None
    return hist_planner, hist_aux


def plan_input(kind, Q, logits, batch):
    """p in Eq. (5), Method.plan_input: the softmax, its one-hot argmax or one-hot labels z_{t+h}.  (B, n, K)"""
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
    """Box-level supervision (Sec. 4.3): a_{t,h} = sum_{n in M_t} alpha_{t,h,n} / sum_{n in I_head} alpha_{t,h,n},
    the share of a query's head-image attention inside the boxes. alpha (B, H, N) (head tokens first),
    box_mask (B, N_v) bool: the head tokens the frame's boxes cover (data.box_token_masks). Returns (B, H)."""
    head = alpha[..., : box_mask.shape[1]]  # (B, H, N_v)
    inside = (head * box_mask[:, None, :].to(head.dtype)).sum(-1)  # (B, H)
    return inside / head.sum(-1).clamp_min(1e-12)


def box_loss(alpha, box_mask):
    """L_box = -mean over frames with a box and positions h of log a_{t,h} (box_attention_share)."""
    share = box_attention_share(alpha, box_mask)  # (B, H)
    has_box = box_mask.any(-1)  # (B,)
    if not has_box.any():
        return share.sum() * 0.0
    return -share[has_box].clamp_min(1e-6).log().mean()


def extra_stage1_loss(model, batch, X_t, X_mask):
    """L_phase + box_weight * L_box (box_mask (B, N_v) in the batch), or the control's KL(y || y_hat)."""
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
    """out ({"flow": L_flow}) with Method.aux_loss and "loss": "histogram_kl" adds hist_weight * KL(y || p_hat),
    p_hat from the final action tokens x (B, H, D); "phase" adds phase_weight * L_phase (Eq. 4) of `plan`."""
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
    """Inverse-phase-frequency weights (Sec. 4.3): w_k = (1 / f_k) / K', f_k the share of training positions
    labelled k, K' the number of phases present (absent ones get 0), so that sum_k f_k w_k = 1."""
    counts = torch.as_tensor(counts, dtype=torch.float64)
    f = counts / counts.sum()
    present = f > 0
    w = torch.zeros_like(f)
    w[present] = 1.0 / (f[present] * present.sum())
    return w.float()


def position_weights(phase_weights, z):
    """Each position's flow-loss weight w_{z_{t+h}} (B, H) from per-phase weights (K,), or None."""
    if phase_weights is None:
        return None
    return phase_weights.to(z.device)[z.clamp_min(0)]  # (B, H); padding labels (-1) read phase 0


# ----------------------------------------------------------------------------- the method table
AUX_WEIGHTS = {"histogram_kl": "hist_weight", "phase": "phase_weight"}  # auxiliary loss -> its ModelConfig weight
KNOB_VALUES = (0.1, 0.3, 1.0, 3.0)  # the one sweep every method with an extra knob gets (reproduce.py --study knobs)


@dataclass(frozen=True)
class Method:
    """What a compared method has and does: the one place that knows methods by name (the model, the
    stages, evaluation and execution read these fields, never a method's name)."""

    name: str
    title: str  # its row name
    group: str  # where the report lists it: "table1", "ablation" or "control"
    planner: str | None = None  # stage-1 part: "ordered" (H queries, Eq. 3), "window_histogram" (one query) or None
    conditions: str | None = None  # the plan reaches the expert "per_position" (Eq. 5-7), "global" or not at all
    plan_input: str | None = None  # what stands for p in Eq. (5): "p", "argmax_p", "ground_truth", "window_histogram"
    train_plan_input: str | None = None  # what stands for p in stage 2's Eq. (5) if not plan_input ("ground_truth")
    uses_Q: bool = False  # W_Q Q_{t,h} enters e_{t,h} (Eq. 5); else e = W_P E_z^T p
    planner_frozen: bool = True  # the planner stays fixed in stage 2 (False: L_flow + L_phase train it)
    aux_loss: str | None = None  # stage-2 loss added to L_flow: "histogram_kl" (KL(y || p_hat)), "phase" (L_phase)
    paper: tuple | str = ()  # Table 1's (joint MAE, cross-phase MAE, hand accuracy), or what Sec. 4.3 says
    identical_to: str | None = None  # a method whose actions it must reproduce bit for bit (Ours-P: Original)
    proposed: bool = False  # the paper's method: the reference of every comparison

    @property
    def knob(self) -> str | None:
        """The ModelConfig field weighting the auxiliary loss: the method's one extra knob (swept)."""
        return AUX_WEIGHTS.get(self.aux_loss)

    @property
    def planner_run(self) -> tuple | None:
        """(stage-1 run folder, train_planner.py --method) of the planner it reads."""
        return PLANNER_RUNS.get(self.planner)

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


PLANNER_RUNS = {"ordered": ("planner", "phaseplan"), "window_histogram": ("planner_histogram", "histogram_film")}
METHOD_TABLE = (
    Method("original", "Original", "table1", paper=(0.044653, 0.051292, 0.90394)),
    Method(
        "histogram", "Future-skill histogram", "table1", aux_loss="histogram_kl", paper=(0.039619, 0.046721, 0.91864)
    ),
    Method(
        "ours_p", "Ours-P", "table1", planner="ordered", identical_to="original", paper=(0.044653, 0.051292, 0.90394)
    ),
    Method(
        "phaseplan",
        "PhasePlan",
        "table1",
        planner="ordered",
        conditions="per_position",
        plan_input="p",
        uses_Q=True,
        paper=(0.034605, 0.041318, 0.93162),
        proposed=True,
    ),
    Method(
        "teacher_forced_id",
        "PhasePlan, stage 2 on the true plan, argmax p",
        "table1",
        planner="ordered",
        conditions="per_position",
        plan_input="argmax_p",
        train_plan_input="ground_truth",
        uses_Q=True,
    ),
    Method(
        "phase_id",
        "Phase ID only",
        "ablation",
        planner="ordered",
        conditions="per_position",
        plan_input="argmax_p",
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
        paper="lower error (upper bound); largest gap on RELEASE hand",
    ),
    Method(
        "histogram_film",
        "Histogram FiLM (control)",
        "control",
        planner="window_histogram",
        conditions="global",
        plan_input="window_histogram",
        paper="not in the paper (the histogram as one global modulation)",
    ),
)
METHODS = {m.name: m for m in METHOD_TABLE}  # name -> Method, table order
PROPOSED = next(m.name for m in METHOD_TABLE if m.proposed)


def method_table_markdown() -> str:
    """The README's method list, generated from METHOD_TABLE (a test keeps the README in step)."""
    rows = [
        "| `--method` | row | planner (stage 1) | conditions the actions | with Q | planner in stage 2 "
        "| auxiliary loss |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in METHOD_TABLE:
        cond = "no" if m.conditions is None else f"{m.conditions}, from {m.plan_input}".replace("_", " ")
        cond += f" (stage 2: from {m.train_plan_input.replace('_', ' ')})" if m.train_plan_input else ""
        frozen = "—" if m.planner is None else ("frozen" if m.planner_frozen else "trained")
        cells = (f"`{m.name}`", m.title, m.planner or "—", cond, "yes" if m.uses_Q else "no", frozen, m.aux_loss or "—")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def random_batch(cfg, batch_size=2, generator=None):
    """A random batch in the model's input layout (tests, benchmarks); sample 0 ends mid-chunk at H/2."""
    g, B, S = generator, batch_size, cfg.image_size
    texts = ["pick the red package from the conveyor and place it in the blue basket", "pick the red package"]
    tokens, token_mask = tokenize([texts[b % 2] for b in range(B)], cfg.vocab, cfg.max_tokens)
    valid = torch.ones(B, cfg.H, dtype=torch.bool)
    valid[0, cfg.H // 2 :] = False
    return {
        "head_past": torch.rand(B, 3, S, S, generator=g) * 2 - 1,
        "head": torch.rand(B, 3, S, S, generator=g) * 2 - 1,
        "wrist": torch.rand(B, 3, S, S, generator=g) * 2 - 1,
        "state": torch.rand(B, cfg.d_s, generator=g) * 2 - 1,
        "tokens": tokens,
        "token_mask": token_mask,
        "actions": torch.rand(B, cfg.H, cfg.d_a, generator=g) * 2 - 1,
        "phase": torch.randint(0, cfg.n_phases, (B, cfg.H), generator=g),
        "valid": valid,
    }
