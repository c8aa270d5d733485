# Whole-specimen stages: images -> segment -> surfaces -> mesh -> assemble -> decks.
# Each writes a stamp under OUT/<specimen>/.stamps/ (also when the stage does not apply
# to a specimen, e.g. images for a specimen that starts from surfaces).

rule images:
    input: spec = lambda w: SPECS[w.specimen]
    output: OUT + "/{specimen}/.stamps/images.json"
    log: OUT + "/{specimen}/logs/images.log"
    shell: "{KP} images {input.spec} --out {OUT}/{wildcards.specimen} --quiet --stamp {output} > {log} 2>&1"

rule segment:
    input: spec = lambda w: SPECS[w.specimen], prev = OUT + "/{specimen}/.stamps/images.json"
    output: OUT + "/{specimen}/.stamps/segment.json"
    log: OUT + "/{specimen}/logs/segment.log"
    shell: "{KP} segment {input.spec} --out {OUT}/{wildcards.specimen} --quiet --stamp {output} > {log} 2>&1"

rule surfaces:
    input: spec = lambda w: SPECS[w.specimen], prev = OUT + "/{specimen}/.stamps/segment.json"
    output: OUT + "/{specimen}/.stamps/surfaces.json"
    log: OUT + "/{specimen}/logs/surfaces.log"
    shell: "{KP} surfaces {input.spec} --out {OUT}/{wildcards.specimen} --quiet --stamp {output} > {log} 2>&1"

rule mesh:
    input: spec = lambda w: SPECS[w.specimen], prev = OUT + "/{specimen}/.stamps/surfaces.json"
    output: OUT + "/{specimen}/.stamps/mesh.json"
    log: OUT + "/{specimen}/logs/mesh.log"
    threads: 2  # the structures are meshed in parallel (MeshParams.workers = 0: this many)
    shell: "KNEEPREP_MESH_WORKERS={threads} {KP} mesh {input.spec} --out {OUT}/{wildcards.specimen} --quiet --stamp {output} > {log} 2>&1"

rule assemble:
    input: spec = lambda w: SPECS[w.specimen], prev = OUT + "/{specimen}/.stamps/mesh.json"
    output: OUT + "/{specimen}/.stamps/assemble.json"
    log: OUT + "/{specimen}/logs/assemble.log"
    shell: "{KP} assemble {input.spec} --out {OUT}/{wildcards.specimen} --quiet --stamp {output} > {log} 2>&1"

rule decks:
    input: spec = lambda w: SPECS[w.specimen], prev = OUT + "/{specimen}/.stamps/assemble.json"
    output: OUT + "/{specimen}/.stamps/decks.json"
    log: OUT + "/{specimen}/logs/decks.log"
    shell: "{KP} decks {input.spec} --out {OUT}/{wildcards.specimen} --quiet --stamp {output} > {log} 2>&1"
