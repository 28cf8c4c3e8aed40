"""WRe-CTDG: Wasserstein Reward-enhanced Counterfactual Data Generation, numeric states
(thesis §4.3.1, §5.3.1, Algorithm 1, Eq. 4.7-4.9).

A BiCoGAN (Lu et al., 2020) trained with WGAN-GP (Gulrajani et al., 2017) on observed
transitions only: the encoder E_u infers the exogenous noise u_{t+1} of a transition and its
reward, the generator G_s is the causal mechanism s_{t+1} = f_s(u_{t+1}, s_t, a_t), and the
critic C scores (frame, noise, s_t, a_t) tuples. Unlike S-CTDG it never sees a ground-truth
counterfactual while training; the held-back validation episodes use them only to report MAE.

Sign convention, Eq. 4.7-4.9 as written (the WGAN-GP one, critic = E[C(fake)] - E[C(real)]):
    W     = E[C(G_s(u, x), u, x)] - E[C(s_{t+1}, E_u(s_{t+1}, x), x)],  u ~ N(0, I), x = (s_t, a_t)
    L_C   = W + lambda_G * GP        (the critic scores encoded tuples high, generated ones low)
    L_G,E = -W + lambda_R * MSE(r)   (generator and encoder pull the two scores together)
so -W, the critic's estimate of the Wasserstein distance between the two joint distributions,
is what the critic drives up and the generator-encoder pair drives back down. (The prose of
§4.3.1 says it the other way round, the pair "minimizes W" and the critic "maximizes" it; the
equations, which match WGAN-GP's objective in §3.3.3, are what is implemented.)

Image states go through a convolutional autoencoder first (thesis Fig. 4.8, Algorithm 1 with
the CAE): `--cae` names a trained one (cae.py), whose frozen encoder E_s turns every frame into a
latent phi; the SCM is learnt on the latents exactly as on numeric frames, and the exported graph
(LatentWReCTDG) encodes, abducts, predicts and decodes with D_s in one.

    python -m ctdg_train wre-ctdg --data data.mcap --out run_dir
    python -m ctdg_train wre-ctdg --data images.mcap --cae cae_run --out run_dir
    python -m ctdg_train export --run run_dir --out model.onnx --golden golden.json
"""

from __future__ import annotations

import csv
import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from . import cae, checkpoint, nets
from .cli import arg
from .dataset import Dataset, read_dataset
from .s_ctdg import counterfactual_pairs, split_by_episode
from .s_ctdg_image import ImageErrors, Pairs, background_of

CHECKPOINT = "wre_ctdg.pt"
REWARD_ACTIVATIONS = ("identity", "tanh", "sigmoid")


@dataclass
class Args:
    data: str = arg(help="MCAP dataset (python -m ctdg_train collect); training reads the observed "
                         "transitions only, the ground-truth counterfactuals score the validation episodes")
    out: str = arg(help="run directory: checkpoint and CSV log")
    iterations: int = arg(10_000, "generator-encoder steps (thesis §5.4.3: 10 000 for WRe-CTDG)", minimum=1)
    critic_steps: int = arg(5, "critic steps per generator-encoder step (thesis silent: WGAN-GP's 5)", minimum=1)
    batch_size: int = arg(32, "transitions per step (thesis §5.4.3: 32)", minimum=1)
    lr: float = arg(1e-4, "Adam learning rate, all three networks (thesis §5.4.3: 1e-4)")
    betas: tuple[float, float] = arg((0.5, 0.9), "Adam betas (thesis §5.4.3: 0.5, 0.9)")
    lambda_gp: float = arg(10.0, "lambda_G, gradient-penalty weight, Eq. 4.9 (thesis silent: WGAN-GP's 10)")
    lambda_reward: float = arg(1.0, "lambda_R, reward-MSE weight, Eq. 4.8, on standardised rewards "
                                    "(thesis silent: 1, so the reward term weighs like one unit of W)")
    lambda_consistency: float = arg(100.0, "lambda_K, weight of the consistency term added to Eq. 4.8: "
                                           "abduction then prediction under the factual action must give "
                                           "back the observed frame (not in the thesis; 0 with --no-residual "
                                           "gives its objective exactly; python_train/README.md says how 100 "
                                           "was chosen)")
    noise_dim: int | None = arg(None, "U, dimension of u_{t+1}; unset: the state dimension D (the "
                                      "collectors add one noise value per state component)", minimum=1)
    reward_activation: str = arg("identity", "E_u's reward output (§5.3.1: Tanh/Sigmoid/Identity). identity "
                                             "on standardised rewards suits every env here: HalfCheetah, Ant "
                                             "and Diabetes rewards are unbounded; tanh and sigmoid give raw "
                                             "rewards in (-1, 1) and (0, 1)", choices=REWARD_ACTIVATIONS)
    encoder_hidden: tuple[int, ...] = arg((256, 512, 512, 256), "E_u hidden widths (thesis §5.3.1)")
    generator_hidden: tuple[int, ...] = arg((256, 512, 256, 128), "G_s hidden widths (thesis §5.3.1)")
    critic_hidden: tuple[int, ...] = arg((256, 512, 256, 128), "C hidden widths (thesis §5.3.1)")
    residual: bool = arg(True, "linear skips from z_{t+1} to u_hat in E_u and from u to the frame in G_s: "
                               "a fixed identity where U = D, learnt where not (see WReCTDG; --no-residual: "
                               "the thesis' plain MLPs)")
    cae: str | None = arg(None, "image states: run directory of a CAE trained on the dataset's frames "
                                "(python -m ctdg_train cae), whose frozen encoder gives the latents "
                                "WRe-CTDG learns on (thesis Fig. 4.8)")
    val_fraction: float = arg(0.1, "share of transitions held back for validation, whole episodes")
    eval_every: int = arg(500, "generator-encoder steps between validation passes", minimum=1)
    seed: int = arg(0, "seeds the split, the initialisation, the batches and the noise draws")
    threads: int = arg(1, "torch CPU threads", minimum=1)


def mlp(width: int, hidden: tuple[int, ...], out: int) -> nn.Sequential:
    """Fully connected, ReLU hidden layers, linear output (thesis §5.3.1)."""
    trunk, width = nets.mlp(width, hidden)
    return nn.Sequential(*trunk, nn.Linear(width, out))


class WReCTDG(nn.Module):
    """E_u, G_s and C over raw values, normalisation inside as buffers (as in s_ctdg.SCTDG).

    A state s_t is a stack of N_S frames; s_{t+1} is s_t shifted by one with the new frame
    S_{t+1} appended. E_u reads both stacks and a_t (§5.3.1: "2 x state dimensions + action");
    G_s outputs only the new frame, the rest of s_{t+1} being known; the critic's tuple is
    (S_{t+1}, u, s_t, a_t), S_{t+1} the only generated part. Discrete actions are one-hot.

    Design choice (`residual`): E_u's noise output and G_s's frame each add a bias-free linear
    map of the one input they must carry through, u_hat = MLP(...) + V z_{t+1} and
    S_hat_{t+1} = MLP(...) + W u. Where the dimensions match (U = D) V and W are the identity,
    fixed: a shortcut as in residual networks, around which the MLPs learn the rest. Where they
    do not, V and W are learnt projections, trained with E_u and G_s. Abduction in the
    collectors' SCMs is subtracting the part of the frame that (s_t, a_t) explain, and an
    8-layer ReLU network alone learns the identity slowly (python_train/README.md, Design
    notes); the shortcut gives it from the start.
    """

    def __init__(self, stack_len: int, state_dim: int, action_dim: int, noise_dim: int,
                 reward_activation: str = "identity", encoder_hidden=(256, 512, 512, 256),
                 generator_hidden=(256, 512, 256, 128), critic_hidden=(256, 512, 256, 128),
                 residual: bool = True):
        super().__init__()
        self.config = {"stack_len": stack_len, "state_dim": state_dim, "action_dim": action_dim,
                       "noise_dim": noise_dim, "reward_activation": reward_activation,
                       "encoder_hidden": list(encoder_hidden), "generator_hidden": list(generator_hidden),
                       "critic_hidden": list(critic_hidden), "residual": residual}
        n, d = stack_len * state_dim, state_dim
        self.encoder = mlp(2 * n + action_dim, encoder_hidden, noise_dim + 1)
        self.generator = mlp(noise_dim + n + action_dim, generator_hidden, d)
        self.critic = mlp(d + noise_dim + n + action_dim, critic_hidden, 1)
        if residual:
            self.encoder_skip = nn.Linear(d, noise_dim, bias=False)
            self.generator_skip = nn.Linear(noise_dim, d, bias=False)
            if noise_dim == d:
                for skip in (self.encoder_skip, self.generator_skip):
                    nn.init.eye_(skip.weight)
                    skip.requires_grad_(False)
        for name, shape in [("state_mean", (stack_len, state_dim)), ("state_std", (stack_len, state_dim)),
                            ("next_mean", (state_dim,)), ("next_std", (state_dim,)),
                            ("reward_mean", (1,)), ("reward_std", (1,))]:
            self.register_buffer(name, torch.zeros(shape) if "mean" in name else torch.ones(shape))

    def fit_normalisation(self, state, next_state, reward) -> None:
        """Statistics of the observed training transitions; a constant column keeps std 1."""
        for prefix, x in [("state", state), ("next", next_state), ("reward", reward)]:
            mean, std = nets.mean_std(x)
            getattr(self, f"{prefix}_mean").copy_(mean)
            getattr(self, f"{prefix}_std").copy_(std)

    def x(self, state, action):
        """X_t = (s_t, a_t), standardised and flattened."""
        return torch.cat([((state - self.state_mean) / self.state_std).flatten(1), action], dim=1)

    def z_next(self, next_state):
        return (next_state - self.next_mean) / self.next_std

    def encode(self, z_next, state, action):
        """E_u(s_{t+1}, s_t, a_t) -> (u_hat, reward pre-activation). The s_{t+1} stack is s_t
        shifted with the new frame, both in the per-position units of the state stack."""
        z_state = (state - self.state_mean) / self.state_std
        last = (z_next * self.next_std + self.next_mean - self.state_mean[-1]) / self.state_std[-1]
        z_following = torch.cat([z_state[:, 1:], last[:, None]], dim=1)
        out = self.encoder(torch.cat([z_following.flatten(1), z_state.flatten(1), action], dim=1))
        u_hat = out[:, :-1] + self.encoder_skip(z_next) if self.config["residual"] else out[:, :-1]
        return u_hat, out[:, -1:]

    def reward(self, head):
        if self.config["reward_activation"] == "tanh":
            return torch.tanh(head)
        if self.config["reward_activation"] == "sigmoid":
            return torch.sigmoid(head)
        return self.reward_mean + self.reward_std * head

    def generate(self, u, state, action):
        """G_s(u, s_t, a_t): the standardised new frame."""
        z = self.generator(torch.cat([u, self.x(state, action)], dim=1))
        return z + self.generator_skip(u) if self.config["residual"] else z

    def score(self, z_next, u, state, action):
        return self.critic(torch.cat([z_next, u, self.x(state, action)], dim=1))

    def forward(self, state, next_state, action, cf_action):
        """Algorithm 1, numeric, one counterfactual per row: abduction, action, prediction."""
        u, _ = self.encode(self.z_next(next_state), state, action)
        z_cf = self.generate(u, state, cf_action)
        _, head = self.encode(z_cf, state, cf_action)
        return self.next_mean + self.next_std * z_cf, self.reward(head), u


class LatentWReCTDG(nn.Module):
    """Algorithm 1 with the CAE as one graph over the contract's image interface: E_s encodes
    each frame of s_t and S_{t+1}, abduction and prediction run on the latents (WReCTDG), D_s
    decodes the counterfactual latent into a frame. Returns (frame, reward, u) like WReCTDG."""

    def __init__(self, autoencoder: cae.ConvAutoencoder, wre: WReCTDG):
        super().__init__()
        self.cae, self.wre = autoencoder, wre
        c = autoencoder.config
        self.config = {**wre.config, "channels": c["channels"], "height": c["height"], "width": c["width"]}
        self.frame = (c["channels"], c["height"], c["width"])

    def forward(self, state, next_state, action, cf_action):
        n = self.wre.config["stack_len"]
        phi = self.cae.encode(state.reshape(-1, *self.frame)).reshape(-1, n, self.cae.latent_dim)
        phi_cf, reward, u = self.wre(phi, self.cae.encode(next_state), action, cf_action)
        return self.cae.decode(phi_cf), reward, u


def latent_view(ds: Dataset, phi: dict[int, np.ndarray]) -> Dataset:
    """`ds` with every frame id replaced by its latent (cae.latents): numeric states of
    latent_dim values, which the rest of this file trains and scores on unchanged."""
    at = lambda ids: np.stack([phi[int(i)] for i in ids.ravel()]).reshape(*ids.shape, -1) if ids.size \
        else np.zeros((*ids.shape, len(next(iter(phi.values())))), np.float32)
    return dataclasses.replace(ds, state=at(ds.state_frames), next_frame=at(ds.next_frame_id),
                               cf_next_frame=at(ds.cf_next_frame_id),
                               metadata={**ds.metadata, "state_kind": "numeric", "state_dim": str(len(phi[min(phi)]))})


@torch.no_grad()
def evaluate_frames(model: LatentWReCTDG, pairs: Pairs, background, chunk: int = 256) -> dict[str, float]:
    """ImageErrors of the whole graph's frames and rewards on every validation pair."""
    model.eval()
    errors = ImageErrors(background)
    for i in range(0, len(pairs), chunk):
        b = pairs.batch(torch.arange(i, min(i + chunk, len(pairs))))
        frame, reward, _ = model(b["state"], b["next_state"], b["action"], b["cf_action"])
        errors.add(frame, b, reward)
    model.train()
    return errors.figures()


def reward_error(model: WReCTDG, head, reward):
    """The reward term of Eq. 4.8: MSE in standardised units for the identity head, raw otherwise."""
    if model.config["reward_activation"] == "identity":
        return ((head - (reward - model.reward_mean) / model.reward_std) ** 2).mean()
    return ((model.reward(head) - reward) ** 2).mean()


def wasserstein(model: WReCTDG, b, z_fake, u, z_real, u_hat):
    """Eq. 4.7: W = E[C(generated tuple)] - E[C(encoded tuple)]."""
    return (model.score(z_fake, u, b["state"], b["action"]).mean()
            - model.score(z_real, u_hat, b["state"], b["action"]).mean())


def critic_loss(model: WReCTDG, b, u, lambda_gp: float):
    """Eq. 4.9: L_C = W + lambda_G GP, generator and encoder held fixed. The penalty is on the
    gradient with respect to frame and noise together, at random points on the line between each
    encoded tuple (S_{t+1}, u_hat) and its generated one (S_hat_{t+1}, u). The thesis writes
    U~ = alpha U + (1 - alpha) U_hat beside Phi~ = alpha Phi + (1 - alpha) Phi_hat, which would pair
    the real frame with the prior's noise; we give alpha to the encoded tuple in both, WGAN-GP's
    interpolation between the two samples the critic compares."""
    with torch.no_grad():
        z_fake = model.generate(u, b["state"], b["action"])
        z_real = model.z_next(b["next_state"])
        u_hat, _ = model.encode(z_real, b["state"], b["action"])
    w = wasserstein(model, b, z_fake, u, z_real, u_hat)
    alpha = torch.rand(len(u), 1)
    z_mix = (alpha * z_real + (1 - alpha) * z_fake).requires_grad_(True)
    u_mix = (alpha * u_hat + (1 - alpha) * u).requires_grad_(True)
    grads = torch.autograd.grad(model.score(z_mix, u_mix, b["state"], b["action"]).sum(), [z_mix, u_mix],
                                create_graph=True)
    penalty = ((torch.cat(grads, dim=1).norm(dim=1) - 1) ** 2).mean()
    return w + lambda_gp * penalty, w, penalty


def generator_loss(model: WReCTDG, b, u, lambda_reward: float, lambda_consistency: float):
    """Eq. 4.8, L_G,E = -W + lambda_R MSE(reward), plus lambda_K MSE(G_s(E_u(s_{t+1}, x), x), S_{t+1});
    only G_s and E_u step on it.

    The added term is the consistency property of counterfactuals: with a'_t = a_t, Algorithm 1
    must return the observed frame. A BiGAN's encoder inverts its generator only at the optimum
    of the adversarial game (Donahue et al., 2017), and Algorithm 1 needs the inversion to be
    exact, since every abduction error reappears in the counterfactual frame; ALICE (Li et al.,
    2017) adds the same reconstruction term for this reason. It cannot replace W: an encoder
    that copies the frame into u reconstructs perfectly, and it is the critic's tuples that make
    u independent of (s_t, a_t), so that the new action, not u, explains the change of outcome.
    """
    z_fake = model.generate(u, b["state"], b["action"])
    z_real = model.z_next(b["next_state"])
    u_hat, head = model.encode(z_real, b["state"], b["action"])
    w = wasserstein(model, b, z_fake, u, z_real, u_hat)
    mse = reward_error(model, head, b["reward"])
    consistency = ((model.generate(u_hat, b["state"], b["action"]) - z_real) ** 2).mean()
    return -w + lambda_reward * mse + lambda_consistency * consistency, w, mse, consistency


def observed(ds: Dataset, rows: np.ndarray) -> dict[str, torch.Tensor]:
    return {"state": torch.from_numpy(ds.state[rows]), "next_state": torch.from_numpy(ds.next_frame[rows]),
            "action": torch.from_numpy(ds.action[rows]), "reward": torch.from_numpy(ds.reward[rows][:, None])}


@torch.no_grad()
def evaluate(model: WReCTDG, pairs: dict[str, torch.Tensor], factual: dict[str, torch.Tensor],
             chunk: int = 4096) -> dict[str, float]:
    """MAE of Algorithm 1's counterfactual frame and reward against the ground truth, beside the
    copy-the-factual baseline (s'_{t+1} = S_{t+1}, r'_{t+1} = r_{t+1}); and the MAE of E_u's
    reward on the observed validation transitions, the reward model f_r on its own."""
    _, head = model.encode(model.z_next(factual["next_state"]), factual["state"], factual["action"])
    err_s = err_r = 0.0
    for i in range(0, len(pairs["state"]), chunk):
        b = {k: v[i:i + chunk] for k, v in pairs.items()}
        s, r, _ = model(b["state"], b["next_state"], b["action"], b["cf_action"])
        err_s += (s - b["cf_next_state"]).abs().sum().item()
        err_r += (r - b["cf_reward"]).abs().sum().item()
    return {
        "mae_state": err_s / pairs["cf_next_state"].numel(), "mae_reward": err_r / len(pairs["state"]),
        "copy_mae_state": (pairs["next_state"] - pairs["cf_next_state"]).abs().mean().item(),
        "copy_mae_reward": (pairs["reward"] - pairs["cf_reward"]).abs().mean().item(),
        "factual_mae_reward": (model.reward(head) - factual["reward"]).abs().mean().item(),
    }


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    return os.path.samefile(a, b) if Path(a).exists() and Path(b).exists() else Path(a).resolve() == Path(b).resolve()


def check_cae_split(cae_args: dict, args: Args) -> None:
    """A CAE trained on this run's dataset must have held back the same episodes (cae.py): those
    split_by_episode draws with the same seed and val_fraction. With others, some of this run's
    validation frames would be frames the CAE was trained on."""
    if not any(same_file(path, args.data) for path in cae_args["data"]):
        return
    theirs, ours = (cae_args["seed"], cae_args["val_fraction"]), (args.seed, args.val_fraction)
    if theirs != ours:
        raise ValueError(f"the CAE in {args.cae} was trained on {args.data} with seed {theirs[0]} and val_fraction "
                         f"{theirs[1]}, this run has {ours[0]} and {ours[1]}: its validation episodes would "
                         f"include frames the CAE trained on; use the CAE's seed and val_fraction")


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    ds = read_dataset(args.data, frames=args.cae is not None)
    image = ds.metadata["state_kind"] == "image"
    if image and args.cae is None:
        raise ValueError(f"{args.data} has image states: train a CAE on its frames (python -m ctdg_train cae) "
                         "and give its run directory with --cae")
    if not image and args.cae is not None:
        raise ValueError(f"{args.data} has numeric states: there are no frames for --cae to encode")
    train_rows, val_rows = split_by_episode(ds, args.val_fraction, rng)
    frames = None  # image states: the CAE, and the validation pairs' pixels with their background
    if image:
        autoencoder, cae_ckpt = cae.load_checkpoint(args.cae)
        check_cae_split(cae_ckpt["args"], args)
        c = autoencoder.config
        if (c["channels"], c["height"], c["width"]) != ds.image_shape:
            raise ValueError(f"the CAE in {args.cae} encodes frames of {c['channels']}x{c['height']}x{c['width']}, "
                             f"{args.data} has {'x'.join(map(str, ds.image_shape))}")
        frames = (autoencoder, Pairs(ds, val_rows), background_of(Pairs(ds, train_rows)))
        pixels = ds
        ds = latent_view(ds, cae.latents(autoencoder, ds))
    train = observed(ds, train_rows)
    val = {k: torch.from_numpy(v) for k, v in counterfactual_pairs(ds, val_rows).items()}
    val_factual = observed(ds, val_rows)
    if len(val["state"]) == 0 and frames:
        raise ValueError(f"{args.data} has no ground-truth counterfactuals in the validation episodes; "
                         "WRe-CTDG on images does not train on them but scores its frames against them")
    if len(val["state"]) == 0:
        # Observations only (a Minari import, a real log): as the dynamics baseline does, validation
        # scores what can be scored, the factual reconstruction (abduction, then prediction under
        # a_t itself, against the observed S_{t+1} and r_{t+1}), where copy-the-factual is exact.
        print(f"{args.data} has no ground-truth counterfactuals: validation scores the factual reconstruction")
        val = {"state": val_factual["state"], "next_state": val_factual["next_state"],
               "action": val_factual["action"], "cf_action": val_factual["action"],
               "cf_next_state": val_factual["next_state"], "cf_reward": val_factual["reward"],
               "reward": val_factual["reward"]}
    print(f"{len(train_rows)} training transitions, {len(val['state'])} validation pairs "
          f"({len(val_rows)} transitions)")

    noise_dim = ds.state_dim if args.noise_dim is None else args.noise_dim
    model = WReCTDG(ds.stack_len, ds.state_dim, ds.action.shape[1], noise_dim, args.reward_activation,
                    args.encoder_hidden, args.generator_hidden, args.critic_hidden, args.residual)
    model.fit_normalisation(train["state"], train["next_state"], train["reward"])
    critic_opt = torch.optim.Adam(model.critic.parameters(), lr=args.lr, betas=args.betas)
    # G_s and E_u, with their skips where those are learnt (U != D)
    gen_opt = torch.optim.Adam([p for name, p in model.named_parameters()
                                if not name.startswith("critic.") and p.requires_grad],
                               lr=args.lr, betas=args.betas)
    noise_dim = model.config["noise_dim"]

    def batch():
        idx = torch.randint(len(train["state"]), (args.batch_size,))
        return {k: v[idx] for k, v in train.items()}, torch.randn(args.batch_size, noise_dim)  # u ~ p_u = N(0, I)

    # Real validation inputs travel with the checkpoint for export's parity check and golden file.
    sample = {k: val[k][:64].clone() for k in ("state", "next_state", "action", "cf_action")}
    extra = {"dataset_metadata": ds.metadata}
    if frames:
        sample = {k: v for k, v in frames[1].batch(torch.arange(min(64, len(frames[1])))).items()
                  if k in ("state", "next_state", "action", "cf_action")}
        extra = {"dataset_metadata": pixels.metadata, "cae": {"config": c, "model": autoencoder.state_dict(),
                                                              "run": str(args.cae), "val": cae_ckpt["val"]}}
    running, start = {"w": [], "critic_loss": [], "gp": [], "gen_loss": [], "reward_mse": [],
                        "consistency": []}, time.time()
    log_path = out / "log.csv"
    scores = ["mae_state", "mae_reward", "copy_mae_state", "copy_mae_reward", "factual_mae_reward"]
    if frames:  # pixel figures, then the latent ones
        scores = ["mae_state", "copy_mae_state", "mae_state_fg", "copy_mae_state_fg", "mae_reward",
                  "copy_mae_reward", *(f"latent_{k}" for k in scores)]
    with open(log_path, "w", newline="") as log_file:
        log = csv.writer(log_file)
        log.writerow(["iteration", "w", "critic_loss", "gradient_penalty", "gen_loss", "reward_mse",
                      "consistency_mse", *(k if "copy" in k else f"val_{k}" for k in scores), "seconds"])
        bar = tqdm(range(1, args.iterations + 1), desc="train WRe-CTDG", unit="it")
        for it in bar:
            for _ in range(args.critic_steps):
                loss, w, gp = critic_loss(model, *batch(), args.lambda_gp)
                critic_opt.zero_grad(set_to_none=True)
                loss.backward()
                critic_opt.step()
                for k, v in (("w", w), ("critic_loss", loss), ("gp", gp)):
                    running[k].append(v.item())
            loss, w, mse, consistency = generator_loss(model, *batch(), args.lambda_reward,
                                                       args.lambda_consistency)
            gen_opt.zero_grad(set_to_none=True)
            loss.backward()  # also reaches the critic's .grad, cleared before its next step
            gen_opt.step()
            running["gen_loss"].append(loss.item())
            running["reward_mse"].append(mse.item())
            running["consistency"].append(consistency.item())
            if it % args.eval_every and it != args.iterations:
                continue
            means = {k: float(np.mean(v)) for k, v in running.items()}
            running = {k: [] for k in running}
            model.eval()
            m = evaluate(model, val, val_factual)
            model.train()
            if frames:
                # the thesis scores WRe-CTDG on latents (§5.4.3); the frames are what augment writes
                m = {**{f"latent_{k}": v for k, v in m.items()},
                     **evaluate_frames(LatentWReCTDG(frames[0], model), frames[1], frames[2])}
            log.writerow([it, *(f"{means[k]:.6g}" for k in ("w", "critic_loss", "gp", "gen_loss", "reward_mse",
                                                        "consistency")),
                          *(f"{m[k]:.6g}" for k in scores),
                          f"{time.time() - start:.1f}"])
            log_file.flush()
            bar.set_postfix(w=f"{means['w']:.3f}", r_mse=f"{means['reward_mse']:.4f}",
                            mae_s=f"{m['mae_state']:.4f}", copy_s=f"{m['copy_mae_state']:.4f}")
            # The latest model is kept, not the best on validation: choosing each run's model by
            # ground truth would hand WRe-CTDG the supervision it is meant to do without (lambda_K's
            # one choice on Acrobot, above, is the exception, python_train/README.md).
            checkpoint.save(out / CHECKPOINT, model, args, val={**m, "iteration": it}, val_sample=sample, **extra)
    print(f"iteration {it}: val MAE state {m['mae_state']:.5f} reward {m['mae_reward']:.5f}; copy-the-factual "
          f"MAE state {m['copy_mae_state']:.5f} reward {m['copy_mae_reward']:.5f}; checkpoint "
          f"{out / CHECKPOINT}, log {log_path}")


def load_checkpoint(run_dir: str | os.PathLike) -> tuple[WReCTDG | LatentWReCTDG, dict]:
    """The trained model, over raw values, or over frames (LatentWReCTDG) when it learnt on a CAE's
    latents, and the checkpoint."""
    model, ckpt = checkpoint.load_model(Path(run_dir) / CHECKPOINT, WReCTDG)
    if "cae" in ckpt:
        model = LatentWReCTDG(checkpoint.build(cae.ConvAutoencoder, ckpt["cae"]), model)
    return model.eval(), ckpt
