# The lenhart2015 healthy right knee (OpenSim-JAM, Apache-2.0; see SOURCE.md and LICENSE):
# a specimen that starts from surfaces (mm, model frame = OpenSim tibia_proximal_r at the
# reference pose: +x anterior, +y superior, +z lateral) and a ligament table instead of
# digitized landmarks.
specimen:
  id: lenhart2015
  side: right
  description: lenhart2015 knee (Lenhart et al. 2015; menisci Smith et al. 2019), surfaces from OpenSim-JAM

structures: [femur, tibia, patella, fibula, femoral_cartilage, medial_tibial_cartilage,
             lateral_tibial_cartilage, patellar_cartilage, medial_meniscus, lateral_meniscus]

surfaces:
  files:
    femur: surfaces/femur_subchondral_bone.stl     # no closed femur bone exists for this subject
    tibia: surfaces/tibia.stl
    patella: surfaces/patella.stl
    fibula: surfaces/fibula.stl
    femoral_cartilage: surfaces/femoral_cartilage.stl   # an open articular sheet
    medial_tibial_cartilage: surfaces/medial_tibial_cartilage.stl
    lateral_tibial_cartilage: surfaces/lateral_tibial_cartilage.stl
    patellar_cartilage: surfaces/patellar_cartilage.stl
    medial_meniscus: surfaces/medial_meniscus.stl
    lateral_meniscus: surfaces/lateral_meniscus.stl

ligaments:
  source: table
  table: ligaments/ligaments_lenhart2015.csv
  linear_strain: 0.03        # e_l; OpenSim transition_strain = 2 e_l = 0.06

menisci:
  enabled: false             # rigid-cartilage model; set true to add the morphed hex menisci

cases:
  - name: anterior_laxity_peer   # the peer simulator's protocol: settle, flex to 25 deg, 0 -> 100 N anterior
    kind: anterior_laxity_peer

conditions:
  - {name: intact, preset: intact}
  - {name: acl_deficient, preset: acl_deficient}
