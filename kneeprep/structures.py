"""Canonical structure names and default label values used across kneeprep."""
from __future__ import annotations

BONES = ("femur", "tibia", "patella", "fibula")
CARTILAGES = ("femoral_cartilage", "medial_tibial_cartilage", "lateral_tibial_cartilage",
              "patellar_cartilage")
MENISCI = ("medial_meniscus", "lateral_meniscus")
STRUCTURES = BONES + CARTILAGES + MENISCI

#: Default label values of kneeprep's own label maps (the pyMSKT convention: 1 femoral cartilage,
#: 2/3 medial/lateral tibial cartilage, 4 patellar cartilage, 5 femur, 6 tibia, 7 patella,
#: 8 fibula, 9 lateral meniscus, 10 medial meniscus; see sample_images/.../SOURCE.md).
DEFAULT_LABELS = {
    "femoral_cartilage": 1, "medial_tibial_cartilage": 2, "lateral_tibial_cartilage": 3,
    "patellar_cartilage": 4, "femur": 5, "tibia": 6, "patella": 7, "fibula": 8,
    "lateral_meniscus": 9, "medial_meniscus": 10,
}

#: Which bone each soft structure sits on (cartilage deep face, meniscus horns).
UNDERLYING_BONE = {
    "femoral_cartilage": "femur", "medial_tibial_cartilage": "tibia",
    "lateral_tibial_cartilage": "tibia", "patellar_cartilage": "patella",
    "medial_meniscus": "tibia", "lateral_meniscus": "tibia",
}

#: Structures whose surfaces are closed (watertight) volumes.
CLOSED = STRUCTURES
