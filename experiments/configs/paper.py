"""The paper's configuration: BLARM at full size on frozen DINOv3 ViT-L/16, TripoSG and PartField features.

Network J = 32 (root + 31), width 512, 16 motion blocks, head dim 64, dropout 0.05; DINOv3 ViT-L/16 at 512 x 512
(`system.dinov3_variant`, a config field), TripoSG on 10,000 points with normals, PartField features; Adam 2e-3 with
gradient clipping; lambda_rec / ent / con = 3 / 0.001 / 0.3; 16-frame windows. What the paper leaves open and this
file chooses is listed in `blarm_jax.train.defaults.paper_config`.

Weights (gated downloads, brought by the user), at the paths the config names (override with
--config.system.dinov3_path=... --config.system.triposg_path=...):
  weights/dinov3-vitl16-pretrain-lvd1689m/   config.json + model.safetensors (Hugging Face layout)
  weights/TripoSG/                           vae/config.json + vae/diffusion_pytorch_model.safetensors

1. Prepare: animated meshes -> 16-frame windows rendered at 512 x 512, 10,000 surface points each:

  .venv/bin/python -m blarm_jax.data.prepare objaverse_animated/ --out data/paper --frames 16 --stride 8 \
      --resolution 512 --points 10000 --workers 16
  .venv/bin/python -m blarm_jax.data.prepare heldout_animated/ --out data/paper --split eval --frames 16 \
      --resolution 512 --points 10000 --max-windows 1

2. PartField (its own code, on the same mesh files): one per-face output per mesh in partfield_out/
   (part_feat_<mesh stem>_0.npy).

3. Cache the frozen encoders' outputs once (every split; data-parallel over the local GPUs; resumable):

  .venv/bin/python -m blarm_jax.features --data data/paper --out data/paper_features \
      --dinov3 weights/dinov3-vitl16-pretrain-lvd1689m --dinov3-variant vitl16 --triposg weights/TripoSG \
      --partfield partfield_out --image-size 512 --batch 8

4. Train on 8 GPUs (one process sees all of them; the global batch of 64 is split 8 per GPU; resumes from the
   workdir's latest checkpoint):

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper.py --workdir workdirs/paper

  On several hosts add `--coordinator HOST0:1234 --num_processes N --process_id I` on each.
  `--config experiments/configs/paper.py:online` runs DINOv3 and TripoSG inside the training step on the frames of
  data/paper instead (the PartField features still come from step 3: point data.train_dir at a dataset that has
  them); `:quick` (or `:online,quick`) is a 20-step check of either.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  return paper_config(arg)
