backbone_str: resnet18_width=0.25
n_rendered_views: 4
multiview_type: TCO+front_3views
remove_TCO_rendering: false
predict_pose_update: true
predict_rendered_views_logits: false
render_normals: true
input_depth: false
render_depth: false
depth_normalization_type: tCR_scale_clamp_center
depth_augmentation: false
depth_augmentation_level: 2
views_inplane_rotations: false
hypotheses_init_method: refiner_gt+noise
n_hypotheses: 1
init_euler_deg_std:
- 15.0
- 15.0
- 15.0
init_trans_std:
- 0.01
- 0.01
- 0.05
n_iterations: 1
add_iteration_fraction: 0.14285714285714285
random_ambient_light: true
n_points_loss: 2000
loss_alpha_pose: 1.0
loss_alpha_renderings_confidence: 0.0
renderings_logits_temperature: 1.0
optimizer: adam
lr: 0.0003
weight_decay: 0.0
clip_grad_norm: 1000.0
batch_size: 16
global_batch_size: 16
epoch_size: 1024
max_minutes: 60.0
max_steps: null
warmup_fraction: 0.07142857142857142
decay_fraction: 0.7142857142857143
amp: auto
pose_head_init: identity
train_vxvy_output_scale: 20.0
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
