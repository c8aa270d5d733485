rule report:
    input:
        spec = lambda w: SPECS[w.specimen],
        prep = OUT + "/{specimen}/.stamps/decks.json",
        tables = lambda w: kp.case_outputs(config, w.specimen, OUT, "kinematics.csv")
    output: OUT + "/{specimen}/report/index.html"
    log: OUT + "/{specimen}/logs/report.log"
    shell: "{KP} report {input.spec} --out {OUT}/{wildcards.specimen} --quiet > {log} 2>&1"
