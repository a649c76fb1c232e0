# Match two shapes with FUSE: load -> landmarks -> geodesic embeddings -> one flow per shape ->
# composed map, refined on the shapes' eigenfunctions (ZoomOut held by the embedding, then
# smooth-shell steps) -> the map's verdict (no truth needed; ``fusereg run`` exits with 3 when it
# fails) -> metrics and pictures. ``--set map.refine.method=none`` keeps the FUSE map
# as it is, ``=zoomout_gfe`` skips the shell steps, ``=zoomout`` refines by plain ZoomOut.
#
#   fusereg run pipelines/match_meshes.yaml --input source=A.ply --input target=B.ply \
#       --input landmarks=landmarks.json --out out/match [--config sample_configs/preview.yaml]
#
# landmarks.json holds one table for both shapes or {"shapes": {stem: table}} (see fusereg.landmarks.format);
# a signed distance field takes its landmarks as 3D positions, snapped onto its level-set samples.
# The optional truth input (.npy/.txt, one target index per source point) turns on error metrics;
# without it, meshes with identical faces (registrations) use the shared vertex index.
name: match_meshes
description: FUSE map between two shapes (geodesic embeddings, one flow per shape, composed map).
inputs:
  source: {description: "source mesh, point cloud or signed distance field (.npz with sdf, origin, spacing; .vti)"}
  target: {description: "target mesh, point cloud or signed distance field"}
  landmarks: {description: "landmarks JSON: one table, or per-shape tables by file stem"}
  truth: {description: "optional ground truth: target index per source point (.npy or .txt)", optional: true}
nodes:
  source_shape:
    stage: load_shape
    inputs: {path: inputs.source}
  target_shape:
    stage: load_shape
    inputs: {path: inputs.target}
  source_landmarks:
    stage: load_landmarks
    inputs: {path: inputs.landmarks, shape: source_shape}
  target_landmarks:
    stage: load_landmarks
    inputs: {path: inputs.landmarks, shape: target_shape}
  source_gfe:
    stage: geodesic_embedding
    inputs: {shape: source_shape, landmarks: source_landmarks}
  target_gfe:
    stage: geodesic_embedding
    inputs: {shape: target_shape, landmarks: target_landmarks}
  source_flow:
    stage: train_flow
    inputs: {shape: source_shape, gfe: source_gfe}
  target_flow:
    stage: train_flow
    inputs: {shape: target_shape, gfe: target_gfe}
  map:
    stage: match
    inputs: {source_gfe: source_gfe, target_gfe: target_gfe, source_flow: source_flow, target_flow: target_flow, source: source_shape, target: target_shape}
    params: {method: fuse, refine: {method: shells}}
  verdict:
    stage: check_map
    inputs: {source: source_shape, target: target_shape, correspondence: map, source_gfe: source_gfe, target_gfe: target_gfe, source_landmarks: source_landmarks, target_landmarks: target_landmarks}
  metrics:
    stage: evaluate
    inputs: {correspondence: map, source: source_shape, target: target_shape, truth_file: inputs.truth}
  picture:
    stage: render_correspondence
    inputs: {source: source_shape, target: target_shape, correspondence: map, source_landmarks: source_landmarks, target_landmarks: target_landmarks}
  error_map:
    stage: render_error_map
    inputs: {correspondence: map, source: source_shape, target: target_shape, truth_file: inputs.truth, landmarks: source_landmarks}
