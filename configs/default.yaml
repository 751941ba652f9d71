# OnlinePG defaults: the paper's settings (CVPR 2026, §4.1 and supplement).
# Every key is documented in src/onlinepg_ti/config.py. Other YAML files override these.
input:
  format: auto          # auto | scannet | replica | redwood | tum
  stride: 1
  max_frames: 0         # 0 = all frames
  priors: null          # folder of 2D priors; null = <scene>/priors
  intrinsics: null      # [fx, fy, cx, cy]; TUM only (else its fr1/fr2/fr3 defaults)
  bad_priors: error     # error | skip: what a keyframe with broken priors does
  layout_defaults: true # apply replica.yaml to a Replica folder, scannet.yaml to ScanNet's own GT (printed)
runtime:
  arch: cpu             # cpu | cuda | vulkan | auto
  seed: 0
mapping:
  enabled: true         # false: no Gaussians; the grids are fused from the depth alone
  keyframe_every: 20    # a keyframe every 20 frames
  alpha: 0.9            # eq. 2: L = alpha * L1(colour) + (1 - alpha) * L1(depth)
  iterations: 20        # optimisation iterations per new keyframe
  history_keyframes: 5  # past keyframes drawn at random once per new keyframe
  batch: all            # all: each iteration = new + history keyframes, one Adam step; one: cycle through them [one is experimental: config.EXPERIMENTAL]
  render_scale: auto    # optimise at this fraction of the input resolution (0.5 = a quarter of the pixels);
                        # auto: 0.5 on cpu and vulkan, 1.0 on cuda (printed at start)
  drop_mixed_depth: false  # render_scale < 1: reduced depth pixels straddling a depth edge stay out of the loss [true is experimental: config.EXPERIMENTAL]
  gap_history: false    # true (insert.every > 0): the frames that insert are kept as views and drawn as history (not the paper's)
  quality_views: 10     # keyframes and non-keyframes rendered at full resolution into quality.json
  insert:               # where a keyframe adds Gaussians (mapping/insertion.py)
    stride: 4      # new Gaussians at every 4th depth pixel the map does not explain
    every: 0       # > 0: every n-th frame between keyframes inserts too (not the paper's)
    silhouette: 0.5    # SplaTAM: a pixel is unexplained where the silhouette is below this ...
    depth_error: 50.0  # ... or the observed surface is in front by > 50 x the median depth error
    edge_aware: false  # true: footprints no wider than the distance to the nearest depth edge or hole [true is experimental: config.EXPERIMENTAL]
    fill_holes: true   # Gaussians also where depth is missing, at the farthest valid depth around the hole
    shape: surface     # new Gaussians flat on the plane fitted around their pixel | isotropic (SplaTAM)
    stretch_clearance: 2.0  # surface: stretched along the tilt only while 2 sigmas stay clear of depth edges
    depth: pixel       # a new Gaussian at its pixel's depth (SplaTAM) | plane: where its ray meets the fitted plane [plane is experimental: config.EXPERIMENTAL]
  cull:                 # which Gaussians a keyframe's iterations render and step
    visible_only: true    # optimise only the Gaussians touching one of the keyframe's 6 views (selective Adam)
    occlusion: true  # ... and, after the first iteration's renders, only those some pixel reached
    depth: true      # each view leaves out the Gaussians wholly behind its observed depth by more than
    depth_margin: 0.10      # ... max(0.10 m,
    depth_margin_rel: 0.05  # ... 5 % of the depth), the depth being the farthest in a
    depth_window: 9         # ... 9 x 9 pixel box (optimisation resolution) around the Gaussian's centre,
    depth_max_window: 33    # ... or 17 x 17 or 33 x 33 for wider footprints (the narrowest that holds it) [other values are experimental: config.EXPERIMENTAL]
  prune:                # after each keyframe's optimisation, remove the Gaussians
    opacity: 0.005        # ... more transparent than this
    scale: 0.5            # ... or larger than this (metres)
    free_space: own       # ... and those the depth of their own keyframe (own) or of any view (batch) sees through [batch is experimental: config.EXPERIMENTAL]
  depth:                # the depth the loss compares and the depth the map outputs
    render: normalized  # eq. 2's depth: normalized (sum w_i z_i / max(silhouette, floor), 2DGS) | expected
                        # (sum w_i z_i, SplaTAM) | median (the depth where T crosses 0.5)
    alpha_floor: 0.5  # normalized: the silhouette below which the division stops growing
    eval: surface    # the depth the map outputs (quality.json's depth_l1_cm, render's PNG): as above, or surface,
    surface_band: 0.10      # ... the mean depth of the Gaussians within max(0.10 m,
    surface_band_rel: 0.05  # ... 5 % of it) of the median depth
  lr:                   # Adam (the paper's, from SplaTAM)
    position: 0.00015
    opacity: 0.05
    scale: 0.001
    color: 0.001
    rotation: 0.01
raster:                 # the rasterizer (docs/rasterizer.md); auto = each arch's own; the schedules change speed only
  near: 0.01            #   metres; Gaussians nearer the camera plane are culled
  forward: auto         # auto | rows | pixels (rows on cpu, pixels elsewhere)
  backward: auto        # auto | rows | tiles | pixels (rows on cpu, pixels elsewhere) [tiles is experimental: config.EXPERIMENTAL]
  sort: auto            # auto | ordered | heap (ordered on cpu, heap elsewhere)
  splat_depth: centre   # centre | affine: a Gaussian's depth at a pixel, its centre's z or z + slope . offset
  bin_cull: ellipse     # ellipse | box: list a Gaussian only in bins its alpha >= 1/255 ellipse reaches, or in all its box meets [box is experimental: config.EXPERIMENTAL]
window:
  size: 12              # keyframes in the sliding window
  step: 7               # keyframes between two window moves
clustering:
  enabled: true
  cues: [O, X, V]
  lambda1: 1.5          # eq. 6: (O + X) > lambda1
  lambda2: 0.8          # eq. 6: V > lambda2
  undersegment_ratio: 0.5   # drop a segment that more than half of the views seeing it split
  min_views: 1          # V only for pairs both visible in >= this many keyframes (1 = the paper; see docs/panoptic.md)
  overlap_visible_only: false   # eq. 4 terms only where the Cont. segment is visible from the keyframe [true is experimental: config.EXPERIMENTAL]
  segments:             # which 2D masks become 3D segments
    min_pixels: 100     # a 2D mask smaller than this makes no 3D segment
    min_voxels: 5
  visibility:           # when a keyframe sees a segment, and which mask contains it
    ratio: 0.3          # a segment is visible in a keyframe when 30% of its voxels are
    contained_ratio: 0.8    # ... and contained by a mask holding 80% of those (MaskClustering)
    occlusion_abs: 0.06 # a voxel is occluded when behind the observed depth by more than 6 cm
    occlusion_rel: 0.02 # + 2% of its depth
    stride: 4           # visibility tests on every 4th depth pixel
grid:
  voxel_size: 0.03      # 3 cm voxels for the spatial attribute grids
  max_depth: 6.0        # metres; farther depth pixels are not fused
  pixel_stride: 1       # fuse every n-th pixel of a keyframe
matching:
  mode: bidirectional   # nn | forward | backward | bidirectional (paper Table 2; eq. 11 = bidirectional)
  feature_samples: 512 # an instance's feature z = mean over at most this many of its voxels (0 = all)
fusion:
  method: onlinepg      # onlinepg: windows matched and fused into the global map; reference: numpy baseline
  min_instance_voxels: 20   # instances with fewer voxels are left out of the outputs
  feature_grid: true    # false: one language feature per instance instead of per voxel (paper Table 3 #2)
  feature_voxels: all   # all | instances: the voxels whose features eq. 12 fuses
  feature_keyframes: new    # new: each keyframe's features enter the map once | window: eq. 12's F_l (paper)
  split_instances: class    # none | class: one class per instance, voxels of another class leave it (paper layer)
  instances: completed      # completed | paper: instances completed over the class map (panoptic/output.py)
  consensus: 0.3            # completed: touching same-class instances whose keyframe masks join them above this merge (0 = off)
  split_consensus: 0.25      # completed: an instance the keyframe masks hold together below this is split (0 = off)
  min_new_instance_voxels: 150  # completed: a same-class component no fused instance reaches becomes one from this size
  cross_consensus: 0.6      # touching instances of two classes whose keyframe masks join them above this merge (0 = off)
  single_class: true        # every voxel of an instance takes the instance's class (a stuff instance's others split off)
  fragment_ratio: 0.0       # experimental: an instance < this x its touching same-class neighbour joins it (0 = off)
eval:
  radius: 0.05          # GT point -> nearest voxel centre within this radius (m)
  exclude_classes: []   # classes left out of the means (ScanNet: otherfurniture)
