# lenhart2015 healthy right knee (OpenSim-JAM, Apache-2.0): a specimen that starts from surfaces.
# Draft schema; the integrator owns the final Specimen schema (kneeprep/specimen.py).
specimen:
  id: lenhart2015
  side: right
  frame: model          # surfaces are already in the model frame (tibia_proximal_r, mm)
  source: SOURCE.md

surfaces:               # structure -> binary STL (mm, model frame)
  femur: surfaces/femur_subchondral_bone.stl     # no closed femur bone for this subject
  tibia: surfaces/tibia.stl
  patella: surfaces/patella.stl
  fibula: surfaces/fibula.stl
  femoral_cartilage: surfaces/femoral_cartilage.stl
  medial_tibial_cartilage: surfaces/medial_tibial_cartilage.stl
  lateral_tibial_cartilage: surfaces/lateral_tibial_cartilage.stl
  patellar_cartilage: surfaces/patellar_cartilage.stl
  medial_meniscus: surfaces/medial_meniscus.stl
  lateral_meniscus: surfaces/lateral_meniscus.stl

landmarks: null         # no digitized points: attachments come from the ligament table

ligaments:              # kneeprep.model.params.LigamentsParams
  table: ligaments/ligaments_lenhart2015.csv
  reference_strain_column: simm_reference_strain   # slack length from L_ref / (1 + e_ref)
  linear_strain: 0.03   # e_l (linear-limit strain); OpenSim transition_strain = 2 e_l = 0.06

menisci:                # kneeprep.model.params.MenisciParams
  enabled: false        # needs hex meshes from the mesh stage

contact:                # kneeprep.model.params.ContactParams
  law: linear
  stiffness: 20.0       # MPa/mm
  friction: 0.01

loads:
  cases: [anterior_laxity_peer, passive_flexion]

conditions: [intact, acl_deficient]

measured:
  dynamic_mri_passive: measured/dynamic_mri/passive_body_transformations.csv
  dynamic_mri_elastic: measured/dynamic_mri/elastic_body_transformations.csv
  anterior_laxity_reference_healthy: reference_simulations/anterior_laxity/healthy_states.csv
  anterior_laxity_reference_acld: reference_simulations/anterior_laxity/acld_states.csv
  passive_flexion_reference: reference_simulations/passive_flexion/states.csv
