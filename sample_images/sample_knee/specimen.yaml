# The bundled sample specimen: a real right-knee label map (pyMSKT, MIT; see SOURCE.md) from which
# CT-like and MR-like grey-level volumes were synthesised (generate.py), the MR with a known rigid
# misalignment (truth.json). Landmarks (bone seeds, epicondyles, plateau, patella points) were
# derived geometrically from the label map, not digitized. Ligament attachments are mapped from
# the lenhart2015 atlas (estimated).
specimen:
  id: sample_knee
  side: right
  description: pyMSKT knee label map with synthesised CT and MR

images:
  ct: {path: ct.nii.gz}
  mr: {path: mr.nii.gz}

landmarks:
  path: landmarks.mrk.json

ligaments:
  source: landmarks          # no ligament points in the file: attachments come from the atlas
  atlas: true
  # the bones are cropped by the image field of view; the atlas ICP leaves the crop caps out
  # (tibia RMS 1.3 mm over the overlap).  The knee was imaged near extension like the atlas (the
  # label map's diaphyses are 6 deg apart), so the atlas reference strains are applied in the
  # imaged pose: the femoral ICP of the atlas's subchondral sheet is loose about the flexion axis
  # (its frame is 12 deg off the diaphysis), so a pose rebuilt from the registrations would not be
  atlas_reference_pose: false

menisci:
  enabled: false             # rigid-cartilage model; the menisci are still meshed by the mesh stage

cases:   # flexion angles are from the imaged pose (Grood-Suntay flexion 6.9 deg there)
  - name: laxity_ap
    kind: laxity
    dof: ap
    magnitude: 80.0
    flexion_deg: [30.0]
  - {name: laxity_vv, kind: laxity, dof: vv, magnitude: 10.0, flexion_deg: [30.0]}
  - {name: laxity_ie, kind: laxity, dof: ie, magnitude: 8.0, flexion_deg: [30.0]}

conditions:
  - {name: intact, preset: intact}
  - {name: acl_deficient, preset: acl_deficient}
