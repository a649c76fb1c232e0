# A raw scan -> its corresponding point on a template body, for every scan point.
#
#   fusereg run scan_to_template --input scan=scan.ply --input template=template.ply \
#       --input template_landmarks=template_landmarks.json --out out/scan
#
# The scan is cleaned (units, floor, clutter, outliers, downsampling, normals), its landmarks are
# detected (or read from the optional scan_landmarks input), and FUSE maps it onto the template's
# surface. The template's flow is kept in the flow cache, so each new scan costs one short
# fine-tuning of it.
name: scan_to_template
description: Raw scan to template correspondence (cleanup, automatic landmarks, FUSE onto the template surface).
inputs:
  scan: {description: "the raw scan: point cloud (PLY, PCD, XYZ, NPY) or mesh (its vertices are used)"}
  template: {description: the template body mesh}
  template_landmarks: {description: "the template's landmarks JSON (head_top, right_hand, right_foot, left_foot, left_hand)"}
  scan_landmarks: {description: "optional: the scan's landmarks JSON (indices or positions) instead of detecting them", optional: true}
nodes:
  raw_scan:
    stage: load_scan
    inputs: {path: inputs.scan}
  cleaned:
    stage: clean_scan
    inputs: {scan: raw_scan.scan, loaded: raw_scan.report}
  template:
    stage: load_shape
    inputs: {path: inputs.template}
    params: {kind: mesh}
  template_landmarks:
    stage: load_landmarks
    inputs: {path: inputs.template_landmarks, shape: template}
  scan_landmarks:
    stage: detect_landmarks
    inputs: {scan: cleaned.scan, template: template, template_landmarks: template_landmarks, landmarks_file: inputs.scan_landmarks}
  scan_gfe:
    # subset: a detection may leave a hidden hand or foot out; both embeddings then use the four.
    stage: geodesic_embedding
    inputs: {shape: cleaned.scan, landmarks: scan_landmarks.scan_embedding}
    params: {subset: true}
  template_gfe:
    stage: geodesic_embedding
    inputs: {shape: template, landmarks: scan_landmarks.template_embedding}
    params: {subset: true}
  scan_flow:
    # Fine-tunes the template's flow: as accurate as training afresh (3000 steps) on FAUST
    # scans, five times faster.
    stage: train_flow
    inputs: {shape: cleaned.scan, gfe: scan_gfe, init: template_flow}
    params: {train: {steps: 500, lr: 1.0e-3}}
  template_flow:
    stage: train_flow
    inputs: {shape: template, gfe: template_gfe}
  correspondence:
    stage: template_correspondence
    inputs: {scan_gfe: scan_gfe, template_gfe: template_gfe, template: template, scan_flow: scan_flow, template_flow: template_flow, scan: cleaned.scan}
    # Refinement on the eigenfunctions (--set correspondence.refine.method=shells) is off here:
    # it halves the scan -> template error on body-scanner scans, but turned the fit of a hard
    # pose (one leg raised) into a silent failure (28 mm off, "ok"); see README, Scans to a template.
    params: {refine: {method: none}}
  colored_scan:
    stage: color_by_template
    inputs: {scan: cleaned.scan, template: template, correspondence: correspondence}
  picture:
    stage: render_template_correspondence
    inputs: {scan: cleaned.scan, template: template, correspondence: correspondence, scan_landmarks: scan_landmarks.landmarks, template_landmarks: template_landmarks}
  summary:
    stage: summarize_template_correspondence
    inputs: {correspondence: correspondence, template: template}
