"""The shipped template and schema doc are generated from the schema and stay in sync."""
import yaml

from kneeprep.specimen import SpecimenFile
from kneeprep.specimen_doc import SCHEMA_MD, TEMPLATE, schema_markdown, template_text


def test_template_is_current():
    assert TEMPLATE.read_text() == template_text(), "run: python -m kneeprep.specimen_doc"
    assert SCHEMA_MD.read_text() == schema_markdown(), "run: python -m kneeprep.specimen_doc"


def test_template_validates_against_the_schema():
    data = SpecimenFile.model_validate(yaml.safe_load(template_text()))
    assert data.specimen.id == "knee01"
    assert data.registration.histogram_bins == 50
