# Match two volumes with FUSE: load (tet files as they are, closed surfaces filled with tets) ->
# boundary landmarks -> geodesic embeddings inside the volumes (with the depth channel) -> one
# flow per volume -> composed map -> the target's fields carried onto the source, metrics, the
# map's verdict (is it plausible without truth: orientation kept, landmarks carried), picture.
#
#   fusereg run pipelines/match_volumes.yaml --input source=A.vtu --input target=B.vtu \
#       --input landmarks=landmarks.json --out out/volumes [--input fields=B_fields.vtu] [--input truth=A__B.npy]
#
# landmarks.json: one table or {"shapes": {stem: table}} (--input target_landmarks=F: the target's
# own file instead); indices must be boundary vertices,
# positions snap to the boundary (see fusereg.volume.landmarks); for a surface input, indices
# count the surface's own vertices. Without it, landmarks are detected on each boundary.
# ``fields``: a tet file over the target's own vertices and tets whose arrays are pulled back
# (default: the target's positions).
# ``truth``: (N_source,) target vertex indices or (N_source, 3) true positions (fusereg.volume.truth).
name: match_volumes
description: FUSE map between two tetrahedral volumes (volumetric geodesics, depth channel, one flow per volume), with field transfer.
inputs:
  source: {description: "source volume: a tet file (.vtu, .msh, .vtk, .mesh, .node/.ele) or a closed surface mesh"}
  target: {description: "target volume, as the source"}
  landmarks: {description: "landmarks JSON: one table, or per-shape tables by file stem (on the boundary; for a surface input, its own vertices); without it, detected on each boundary", optional: true}
  target_landmarks: {description: "the target's own landmarks JSON, read instead of landmarks for the target", optional: true}
  fields: {description: "optional tet file over the target's vertices and tets, whose arrays are carried to the source", optional: true}
  truth: {description: "optional ground truth (.npy): target vertex per source vertex, or true positions", optional: true}
nodes:
  source_volume:
    stage: load_volume
    inputs: {path: inputs.source}
  target_volume:
    stage: load_volume
    inputs: {path: inputs.target}
  source_landmarks:
    stage: load_volume_landmarks
    inputs: {path: inputs.landmarks, volume: source_volume, volume_file: inputs.source}
  target_landmarks:
    stage: load_volume_landmarks
    inputs: {path: inputs.landmarks, own_path: inputs.target_landmarks, volume: target_volume, volume_file: inputs.target}
  source_gfe:
    stage: geodesic_embedding
    inputs: {shape: source_volume, landmarks: source_landmarks}
  target_gfe:
    stage: geodesic_embedding
    inputs: {shape: target_volume, landmarks: target_landmarks}
  source_flow:
    stage: train_flow
    inputs: {shape: source_volume, gfe: source_gfe}
  target_flow:
    stage: train_flow
    inputs: {shape: target_volume, gfe: target_gfe}
  map:
    stage: match
    inputs: {source_gfe: source_gfe, target_gfe: target_gfe, source_flow: source_flow, target_flow: target_flow}
    params: {method: fuse}
  transferred:
    stage: transfer_fields
    inputs: {source: source_volume, target: target_volume, correspondence: map, fields: inputs.fields}
  metrics:
    stage: evaluate_volumes
    inputs: {source: source_volume, target: target_volume, correspondence: map, truth_file: inputs.truth}
  verdict:
    stage: check_volume_map
    inputs: {source: source_volume, target: target_volume, correspondence: map, source_landmarks: source_landmarks, target_landmarks: target_landmarks}
  picture:
    stage: render_volume_correspondence
    inputs: {source: source_volume, target: target_volume, correspondence: map}
