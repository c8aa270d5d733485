# Per condition x load case: solve and post-process, in parallel across cases.

rule solve:
    input: OUT + "/{specimen}/.stamps/decks.json"
    output: OUT + "/{specimen}/{condition}/{case}/results.h5"
    log: OUT + "/{specimen}/logs/solve_{condition}_{case}.log"
    threads: 1
    resources: mem_mb = 4000
    shell: "{KP} solve {OUT}/{wildcards.specimen}/{wildcards.condition}/{wildcards.case}/{wildcards.case}.kdeck --quiet > {log} 2>&1"

rule post:
    input:
        spec = lambda w: SPECS[w.specimen],
        results = OUT + "/{specimen}/{condition}/{case}/results.h5"
    output: OUT + "/{specimen}/{condition}/{case}/kinematics.csv"
    log: OUT + "/{specimen}/logs/post_{condition}_{case}.log"
    shell: "{KP} post {input.spec} --out {OUT}/{wildcards.specimen} --condition {wildcards.condition} --case {wildcards.case} --quiet > {log} 2>&1"
