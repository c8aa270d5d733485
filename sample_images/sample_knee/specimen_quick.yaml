# A quicker variant of specimen.yaml for the pipeline's end-to-end test: the same images and
# landmarks, a coarser registration pyramid, the tibiofemoral structures only and a short
# anterior-posterior laxity test. Not for results: use specimen.yaml.
specimen:
  id: sample_knee_quick
  side: right
  description: sample_knee, tibiofemoral structures only, short AP laxity (pipeline test)

images:
  ct: {path: ct.nii.gz}
  mr: {path: mr.nii.gz}

registration:
  shrink_factors: [4, 2]
  smoothing_sigmas_mm: [2.0, 1.0]
  iterations: 150

landmarks:
  path: landmarks.mrk.json

structures: [femur, tibia, fibula, femoral_cartilage, medial_tibial_cartilage, lateral_tibial_cartilage]

ligaments:
  source: landmarks
  atlas: true
  # the bones are cropped by the image field of view; the atlas ICP leaves the crop caps out
  # (tibia RMS 1.3 mm over the overlap).  The knee was imaged near extension like the atlas (the
  # label map's diaphyses are 6 deg apart), so the atlas reference strains are applied in the
  # imaged pose: the femoral ICP of the atlas's subchondral sheet is loose about the flexion axis
  # (its frame is 12 deg off the diaphysis), so a pose rebuilt from the registrations would not be
  atlas_reference_pose: false

menisci:
  enabled: false

cases:
  - {name: laxity_ap, kind: laxity, dof: ap, magnitude: 80.0, flexion_deg: [30.0],
     settle: 0.1, flex_time: 0.2, hold_time: 0.05, ramp_time: 0.2}

conditions:
  - {name: intact, preset: intact}
  - {name: acl_deficient, preset: acl_deficient}
