"""Makes a small LeRobot ACT policy that reads one wrist image and nothing else, trained a few
steps with LeRobot's own loss on a LeRobot dataset dmdflow wrote, and saves it as LeRobot
saves a policy (config, weights, pre- and post-processor with the dataset's statistics): the
input tools/train_policy.py's `export-lerobot` takes.

Usage: make_act_policy.py DATASET OUT STEPS

Small on purpose (dim 32, one encoder and one decoder layer, random ResNet-18: nothing is
downloaded); one action per call (chunk_size = n_action_steps = 1), which is how a DMD
sample is meant to be used.
"""

import sys

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.act.processor_act import make_act_pre_post_processors


def main():
    root, out, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
    torch.manual_seed(0)
    torch.set_num_threads(1)
    ds = LeRobotDataset("local/dmdflow", root=root)
    (camera,) = ds.meta.camera_keys
    h, w, c = ds.meta.features[camera]["shape"]
    actions = ds.meta.features["action"]["shape"][0]
    config = ACTConfig(
        input_features={camera: PolicyFeature(type=FeatureType.VISUAL, shape=(c, h, w))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(actions,))},
        chunk_size=1, n_action_steps=1, dim_model=32, n_heads=2, dim_feedforward=64,
        n_encoder_layers=1, n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None,
        device="cpu")
    policy = ACTPolicy(config)
    pre, post = make_act_pre_post_processors(config, dataset_stats=ds.meta.stats)
    optimiser = torch.optim.Adam(policy.parameters(), lr=1e-4)
    policy.train()
    for step in range(steps):
        items = [ds[i] for i in range(2 * step, 2 * step + 2)]
        # The state goes in as LeRobot's trainer passes every column; ACT reads it only for its
        # device here (its config has no state feature).
        batch = {camera: torch.stack([it[camera] for it in items]),
                 "observation.state": torch.stack([it["observation.state"] for it in items]),
                 "action": torch.stack([it["action"] for it in items])}
        batch = pre(batch)
        batch["action"] = batch["action"].unsqueeze(1)  # a chunk of one
        batch["action_is_pad"] = torch.zeros(2, 1, dtype=torch.bool)
        loss, _ = policy.forward(batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    policy.eval()
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    print(out)


if __name__ == "__main__":
    main()
