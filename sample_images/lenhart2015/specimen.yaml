# lenhart2015 healthy right knee (OpenSim-JAM, Apache-2.0; see SOURCE.md): a specimen that
# starts from surfaces already in the model frame (OpenSim tibia_proximal_r, mm).
schema_version: 1
specimen:
  id: lenhart2015
  side: right
  description: "Lenhart et al. 2015 knee (MRI of one healthy female subject), menisci from Smith et al. 2019"

surfaces:
  files:
    femur: surfaces/femur_subchondral_bone.stl   # no closed femur bone exists for this subject
    tibia: surfaces/tibia.stl
    patella: surfaces/patella.stl
    fibula: surfaces/fibula.stl
    femoral_cartilage: surfaces/femoral_cartilage.stl
    medial_tibial_cartilage: surfaces/medial_tibial_cartilage.stl
    lateral_tibial_cartilage: surfaces/lateral_tibial_cartilage.stl
    patellar_cartilage: surfaces/patellar_cartilage.stl
    medial_meniscus: surfaces/medial_meniscus.stl
    lateral_meniscus: surfaces/lateral_meniscus.stl

ligaments:
  source: table                 # the table is this knee's own ligament set (model frame)
  table: ligaments/ligaments_lenhart2015.csv
  slack_from: table             # slack lengths of lenhart2015.osim (reproduce the SIMM reference strains)
  linear_strain: 0.03           # e_l; OpenSim transition_strain = 2 e_l = 0.06

materials:
  anatomical_frames: identity  # the surfaces are in the OpenSim anatomical body frames
  frames:                      # OpenSim patella_r frame = default pf translation (53, 5, 4) mm
    patella: [[1, 0, 0, 53.0], [0, 1, 0, 5.0], [0, 0, 1, 4.0], [0, 0, 0, 1]]

mesh:
  frame: opensim                # surfaces are in OpenSim body axes (+x anterior, +y superior, +z lateral)

menisci:
  enabled: false                # set true once the mesh stage gives OUT/mesh/<meniscus>.vtu

contact:
  cartilage: {law: linear, friction: 0.01}   # slope from the elastic foundation (E 5 MPa, nu 0.45, 4 mm)

cases:
  - {kind: anterior_laxity_peer, name: anterior_laxity_peer,
     load_file: reference_simulations/anterior_laxity/external_loads.csv}
  - {kind: passive_flexion, name: passive_flexion, max_flexion_deg: 90}
  - {kind: dynamic_mri, name: dynamic_mri_inertia, protocol: measured/dynamic_mri/kfec_inertia.csv}
  - {kind: dynamic_mri, name: dynamic_mri_elastic, protocol: measured/dynamic_mri/kfec_elastic.csv}

conditions:
  - {name: intact, preset: intact}
  - {name: acl_deficient, preset: acl_deficient}

measured:
  # pairing of the measured "passive" trial with the inertial-load protocol is assumed
  # the trials are 60 phase-binned frames of one 2 s cycle (0.5 Hz): compared with the second
  # simulated cycle (protocol 3..5 s after the 0.2 s settle step), phase matched on the flexion
  - {path: measured/dynamic_mri/passive_body_transformations.sto, case: dynamic_mri_inertia, condition: intact, role: fit,
     align: cycle, cycle_start_s: 3.2, cycle_period_s: 2.0}
  - {path: measured/dynamic_mri/elastic_body_transformations.sto, case: dynamic_mri_elastic, condition: intact, role: holdout,
     align: cycle, cycle_start_s: 3.2, cycle_period_s: 2.0}
