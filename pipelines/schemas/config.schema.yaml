$schema: "http://json-schema.org/draft-07/schema#"
description: kneeprep Snakemake pipeline configuration
type: object
properties:
  out:
    type: string
    description: folder holding one build directory per specimen
    default: results
  specimens:
    type: object
    description: specimen name -> path of its specimen.yaml
    additionalProperties: {type: string}
    minProperties: 1
  conditions:
    type: object
    description: specimen name -> list of condition names to run (default all)
    additionalProperties: {type: array, items: {type: string}}
  cases:
    type: object
    description: specimen name -> list of load-case names to run (default all)
    additionalProperties: {type: array, items: {type: string}}
required: [specimens]
additionalProperties: false
