# A raw scan -> a fitted parametric body, and the scan itself re-posed (T-pose by default).
#
#   fusereg run scan_to_body --input scan=scan.ply --out out/body
#   fusereg run scan_to_body --input scan=scan.ply --input body_model=models/SMPLX_NEUTRAL.npz \
#       --set body=smplx --out out/body
#
# (``fusereg register SCAN --out DIR`` runs this graph and gathers its results under readable
# names.) The scan is cleaned, its landmarks detected (or read from scan_landmarks), FUSE maps it
# onto the body model's template (its mean body at rest), the model is fitted to those
# correspondences by MSE, and the scan is re-posed both ways: inverse-then-forward skinning
# (reposed_lbs) and the paper's offsets (reposed_offsets). ``--set pose=A`` or the pose_file
# input picks another target pose. ``verdict`` judges the fit (fusereg.body.plausibility) and
# ``final_correspondence`` is the map the fit gives (``colored_scan``: the scan in its colours;
# ``residuals``: each scan point's distance to the fit); ``--set scan_landmarks.hypothesis=1``
# follows the runner-up landmark labelling (``fusereg register`` does so itself when in doubt).
name: scan_to_body
description: Raw scan to a fitted body model and the re-posed scan (cleanup, landmarks, FUSE onto the template, MSE fit, re-posing).
inputs:
  scan: {description: "the raw scan: point cloud (PLY, PCD, XYZ, NPY) or mesh (kept a mesh when clean enough)"}
  scan_landmarks: {description: "optional: the scan's landmarks JSON (indices or positions) instead of detecting them", optional: true}
  body_model: {description: "the SMPL-X model file (SMPLX_NEUTRAL.npz) when body=smplx; Anny needs none", optional: true}
  pose_file: {description: "optional: target pose JSON (see fusereg.body.model) instead of the named pose", optional: true}
  joints: {description: "optional: the capture's 3D joints (Kinect v2 CSV/JSON, OpenPose BODY_25, COCO-17; see fusereg.body.joints), a start and an anchor for the fit", optional: true}
nodes:
  raw_scan:
    stage: load_scan
    inputs: {path: inputs.scan}
  cleaned:
    stage: clean_scan
    inputs: {scan: raw_scan.scan, loaded: raw_scan.report}
  template:
    stage: body_template
    inputs: {model_file: inputs.body_model}
  scan_landmarks:
    stage: detect_landmarks
    inputs: {scan: cleaned.scan, template: template.template, template_landmarks: template.landmarks, landmarks_file: inputs.scan_landmarks}
  scan_gfe:
    # subset: a detection may leave a hidden hand or foot out; both embeddings then use the four.
    stage: geodesic_embedding
    inputs: {shape: cleaned.scan, landmarks: scan_landmarks.scan_embedding}
    params: {subset: true}
  template_gfe:
    stage: geodesic_embedding
    inputs: {shape: template.template, landmarks: scan_landmarks.template_embedding}
    params: {subset: true}
  template_flow:
    stage: train_flow
    inputs: {shape: template.template, gfe: template_gfe}
  scan_flow:
    # Fine-tunes the template's flow (see scan_to_template.yaml).
    stage: train_flow
    inputs: {shape: cleaned.scan, gfe: scan_gfe, init: template_flow}
    params: {train: {steps: 500, lr: 1.0e-3}}
  correspondence:
    stage: template_correspondence
    inputs: {scan_gfe: scan_gfe, template_gfe: template_gfe, template: template.template, scan_flow: scan_flow, template_flow: template_flow, scan: cleaned.scan}
    # Refinement on the eigenfunctions (--set correspondence.refine.method=shells) is off here:
    # it halves the scan -> template error on body-scanner scans, but turned the fit of a hard
    # pose (one leg raised) into a silent failure (28 mm off, "ok"); see README, Scans to a template.
    params: {refine: {method: none}}
  body_starts:
    # Starts that need no landmarks (fusereg.body.start): the body stood up in the scan in the
    # poses people are scanned in (and posed to the capture's joints), coarse-fitted and judged.
    stage: body_starts
    inputs: {scan: cleaned.scan, template: template.template, template_landmarks: template.landmarks, model_file: inputs.body_model, joints: inputs.joints, cleanup: cleaned.report}
  body_start:
    # One of them in the form of FUSE's map; fusereg register rewires the fit to it when that
    # route wins (README, Real captures).
    stage: body_start
    inputs: {scan: cleaned.scan, starts: body_starts, template: template.template, template_landmarks: template.landmarks, model_file: inputs.body_model}
  coarse_fit:
    # FUSE's map fitted quickly on the same coarse cloud and judged: ranks it against the starts.
    stage: coarse_fit
    inputs: {scan: cleaned.scan, correspondence: correspondence, template: template.template, template_landmarks: template.landmarks, model_file: inputs.body_model}
  body_fit:
    stage: fit_body
    inputs: {scan: cleaned.scan, correspondence: correspondence, model_file: inputs.body_model, scan_landmarks: scan_landmarks.scan_embedding, template_landmarks: scan_landmarks.template_embedding}
  reposed_lbs:
    stage: repose_scan
    inputs: {scan: cleaned.scan, correspondence: correspondence, fit: body_fit, model_file: inputs.body_model, pose_file: inputs.pose_file}
    params: {method: lbs}
  reposed_offsets:
    stage: repose_scan
    inputs: {scan: cleaned.scan, correspondence: correspondence, fit: body_fit, model_file: inputs.body_model, pose_file: inputs.pose_file}
    params: {method: offsets}
  verdict:
    # Is the fit plausible? (fusereg.body.plausibility: documented tests with limits)
    stage: assess_registration
    inputs: {scan: cleaned.scan, fit: body_fit, template: template.template, template_landmarks: template.landmarks, model_file: inputs.body_model}
  final_correspondence:
    # The correspondence the fit gives: each scan point's closest point on the fitted body.
    stage: fit_correspondence
    inputs: {scan: cleaned.scan, fit: body_fit, template: template.template}
  fit_landmarks:
    stage: fitted_landmarks
    inputs: {scan: cleaned.scan, fit: body_fit, template_landmarks: template.landmarks}
  correspondence_picture:
    stage: render_template_correspondence
    inputs: {scan: cleaned.scan, template: template.template, correspondence: final_correspondence, scan_landmarks: scan_landmarks.landmarks, template_landmarks: template.landmarks, fit: body_fit}
  fit_picture:
    stage: render_body_fit
    inputs: {scan: cleaned.scan, fit: body_fit, template: template.template, template_landmarks: template.landmarks}
  residual_picture:
    stage: render_fit_residuals
    inputs: {scan: cleaned.scan, fit: body_fit, template: template.template, template_landmarks: template.landmarks}
  reposed_picture:
    stage: render_reposed
    inputs: {reposed: reposed_lbs, template: template.template, template_landmarks: template.landmarks}
  summary:
    stage: summarize_body_fit
    inputs: {fit: body_fit, correspondence: correspondence, verdict: verdict, landmarks_report: scan_landmarks.report, model_file: inputs.body_model}
  colored_scan:
    # The cleaned scan in the colours of its template points, by the fit's correspondence.
    stage: color_by_template
    inputs: {scan: cleaned.scan, template: template.template, correspondence: final_correspondence}
  residuals:
    # Each cleaned scan point's distance to the fitted surface (m).
    stage: fit_distances
    inputs: {fit: body_fit}
