#!/usr/bin/env python3
"""The official PyTorch LeLaN networks timed on this machine: the baseline `lelan bench` is held to.

The fast-CPU issue states PyTorch's figures for "this kind of 2-core machine" (about 30 ms per
`lelan` frame, 75 ms per `lelan_col` frame, 1.5 s per AdamW step at batch 16). Machines differ
(an AVX-512 Xeon one day, an AVX2-only EPYC another), so this script measures them again on the
machine at hand, from the official code itself, imported from a checkout the user supplies:

    pip install torch torchvision efficientnet_pytorch==0.7.1
    git clone https://github.com/NHirose/learning-language-navigation /path/to/lelan-official
    python3 benches/pytorch_baseline.py --official /path/to/lelan-official

and then, on the same machine, `lelan bench --preset official,official_col --batch 1` and
`lelan bench --train --preset official --batch 16`. Nothing here is part of the Rust build or of
CI; the script fetches nothing.

What is timed, with random weights and inputs (the same work as `lelan bench`):
* forward: `vision_encoder(obs_img, feat_text[, current_img])` then `dist_pred_net`, in
  `torch.inference_mode()` and eval mode; the CLIP text feature is an input (the official code
  computes it under `no_grad`, once per prompt), so CLIP is not timed, as in `lelan bench`.
* training step: the forward in train mode, the kinematic integration and J_pose + J_smooth as
  `train_lelan` computes them (section 10 and 11 of the reference), `zero_grad`, `backward`,
  `AdamW.step` over the vision encoder and head. The EMA update that `train_lelan` also runs is
  not timed (our trainer has none).
Each figure is the median of `--runs` timed runs after `--warmup` untimed ones.
"""

import argparse
import math
import statistics
import sys
import time
import types


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--official", required=True,
                   help="checkout of NHirose/learning-language-navigation (the folder holding train/)")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    p.add_argument("--batch", default="1,8", help="forward batch sizes (default 1,8)")
    p.add_argument("--runs", type=int, default=20, help="timed forward runs (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed runs first (default 3)")
    p.add_argument("--train-batch", type=int, default=16, help="training batch (default 16; 0 = skip)")
    p.add_argument("--train-runs", type=int, default=5, help="timed training steps (default 5)")
    p.add_argument("--variants", default="lelan,lelan_col", help="networks to time (default lelan,lelan_col)")
    return p.parse_args()


def import_official(root):
    """The official modules, with `clip` stubbed when it is not installed: lelan_comp.py imports
    it at the top but the vision encoder never calls it."""
    sys.path.insert(0, f"{root}/train")
    try:
        import clip  # noqa: F401
    except ImportError:
        sys.modules["clip"] = types.ModuleType("clip")
    from vint_train.models.lelan.lelan import DenseNetwork_lelan
    from vint_train.models.lelan.lelan_comp import (LeLaN_clip_FiLM, LeLaN_clip_FiLM_temp,
                                                    replace_bn_with_gn)
    return LeLaN_clip_FiLM, LeLaN_clip_FiLM_temp, DenseNetwork_lelan, replace_bn_with_gn


def build(variant, official):
    """The networks as train/train.py builds them from train/config/lelan{,_col}.yaml."""
    film, film_temp, head, replace_bn_with_gn = official
    kw = dict(obs_encoding_size=256, mha_num_attention_heads=4, mha_num_attention_layers=4,
              mha_ff_dim_factor=4, feature_size=4096, clip_type="ViT-B/32")
    if variant == "lelan":
        encoder = film(context_size=0, **kw)
    elif variant == "lelan_col":
        encoder = film_temp(context_size=1, obs_encoder="efficientnet-b0", **kw)
    else:
        raise SystemExit(f"unknown variant `{variant}` (lelan, lelan_col)")
    return replace_bn_with_gn(encoder), head(embedding_dim=256, control_horizon=24)


def inputs(torch, variant, batch):
    x = {"obs_img": torch.randn(batch, 3, 224, 224), "feat_text": 0.3 * torch.randn(batch, 512)}
    if variant == "lelan_col":
        # LeLaN_clip_FiLM_temp.forward(obs_img = the 96² stack of history and current frame,
        # feat_text, current_img = the 224² current frame).
        x = {"obs_img": torch.randn(batch, 6, 96, 96), "feat_text": x["feat_text"],
             "current_img": x["obs_img"]}
    return x


def final_position(torch, v, w, dt=0.333):
    """The end point of the official integrator (`robot_pos_model_fix`): 4×4 odometry products
    over the 24 commands, written from the reference's equations."""
    sinc = lambda a: torch.sin(math.pi * a + 1e-9) / (math.pi * a + 1e-9)
    acc = torch.eye(4).unsqueeze(0).repeat(v.shape[0], 1, 1)
    for i in range(v.shape[1]):
        theta = -w[:, i] * dt
        z = v[:, i] * dt * sinc(-theta / math.pi)
        x = -v[:, i] * dt * sinc(-theta / (2 * math.pi)) * torch.sin(-theta / 2)
        odom = torch.zeros(v.shape[0], 4, 4)
        odom[:, 0, 0], odom[:, 0, 2] = torch.cos(theta), torch.sin(theta)
        odom[:, 2, 0], odom[:, 2, 2] = -torch.sin(theta), torch.cos(theta)
        odom[:, 1, 1], odom[:, 3, 3] = 1.0, 1.0
        odom[:, 0, 3], odom[:, 2, 3] = x, z
        acc = torch.matmul(acc, odom)
    return torch.stack([acc[:, 0, 3], acc[:, 2, 3]], dim=1)


def median_ms(fn, runs, warmup):
    times = []
    for r in range(warmup + runs):
        t = time.perf_counter()
        fn()
        if r >= warmup:
            times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def main():
    args = parse_args()
    import torch
    torch.set_num_threads(args.threads)
    official = import_official(args.official)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"mkldnn {torch.backends.mkldnn.is_available()}, CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}")
    for variant in args.variants.split(","):
        torch.manual_seed(0)
        encoder, head = build(variant, official)
        encoder.eval()
        head.eval()
        for batch in [int(b) for b in args.batch.split(",")]:
            x = inputs(torch, variant, batch)
            with torch.inference_mode():
                med, low = median_ms(lambda: head(encoder(**x)), args.runs, args.warmup)
            print(f"pytorch {variant:<9} forward batch {batch:>3}: {med / batch:7.2f} ms/frame "
                  f"(median of {args.runs}; min {low / batch:.2f})")
        if args.train_batch == 0:
            continue
        encoder.train()
        head.train()
        params = list(encoder.parameters()) + list(head.parameters())
        optimizer = torch.optim.AdamW(params, lr=1e-4)
        x = inputs(torch, variant, args.train_batch)
        target = torch.randn(args.train_batch, 2)

        def step():
            mse = torch.nn.functional.mse_loss
            v, w = head(encoder(**x))
            pose = mse(final_position(torch, v, w), target)
            smooth = mse(v[:, :-1], v[:, 1:]) + mse(w[:, :-1], w[:, 1:])
            loss = pose + smooth
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        med, low = median_ms(step, args.train_runs, 2)
        print(f"pytorch {variant:<9} train step batch {args.train_batch:>3}: {med:7.0f} ms "
              f"({1e3 * args.train_batch / med:.1f} samples/s; median of {args.train_runs}, "
              f"min {low:.0f} ms)")


if __name__ == "__main__":
    main()
