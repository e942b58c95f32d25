backbone_str: resnet18_width=0.25
n_rendered_views: 1
multiview_type: 1view_TCO
remove_TCO_rendering: true
predict_rendered_views_logits: true
predict_pose_update: false
render_normals: true
input_depth: false
render_depth: false
depth_normalization_type: tCR_scale_clamp_center
depth_augmentation: false
views_inplane_rotations: true
hypotheses_init_method: coarse_classif_multiview_paper
coarse_hypotheses_placement: object
n_hypotheses: 6
p_force_positive: 0.7
n_iterations: 1
init_euler_deg_std:
- 15.0
- 15.0
- 15.0
init_trans_std:
- 0.01
- 0.01
- 0.05
random_ambient_light: true
renderings_logits_temperature: 1.0
loss_alpha_renderings_confidence: 1.0
loss_alpha_pose: 1.0
optimizer: adam
lr: 0.0003
weight_decay: 0.0
clip_grad_norm: 1000.0
batch_size: 4
global_batch_size: 4
epoch_size: 512
max_minutes: 90.0
max_steps: null
warmup_fraction: 0.07142857142857142
decay_fraction: 0.7142857142857143
amp: auto
train_datasets:
- ds_name: /work/train_work/synt
renderer: megapose_core
hardware:
  n_gpus: 1
object_region:
- 240
- 320
render_size:
- 120
- 160
