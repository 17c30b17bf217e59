#!/usr/bin/env python3
"""RESULTS' table of the development probes: one row per folder under runs/probes/ (protocol v8)."""
import csv,sys,glob,os
print("| probe | seed, variant | episodes run | grasps in the random phase | grasps after it | last 100: success, topple, mean r_ext | r_int per step (last 100) | greedy success, every eval | ITM nodes |")
print("|---|---|---|---|---|---|---|---|---|")
for d in sorted(glob.glob('runs/probes/*/')):
    m=list(csv.DictReader(open(d+'metrics.csv')))
    if not m: continue
    name=os.path.basename(d.rstrip('/'))
    cfg=open(d+'config.toml').read()
    rs=0
    for l in cfg.splitlines():
        if l.startswith('random_steps'): rs=int(l.split('=')[1])
    steps=0; rp=0; ap=0
    for r in m:
        steps+=int(r['steps'])
        if steps<=rs: rp+= r['success']=='1'
        else: ap+= r['success']=='1'
    last=m[-100:]; st=sum(int(r['steps']) for r in last)
    ev=list(csv.DictReader(open(d+'eval.csv'))) if os.path.exists(d+'eval.csv') else []
    g=max([float(e['success_rate']) for e in ev] or [0])
    import re
    mm=re.match(r'(.*)-(la|none|static)-s(\d+)$', name)
    probe, variant, seed = mm.group(1), mm.group(2), mm.group(3)
    print(f"| {probe} | {seed}, {variant} | {len(m)} | {rp if rs else '—'} | {ap} | {100*sum(r['success']=='1' for r in last)/len(last):.0f}%, {100*sum(r['toppled']=='1' for r in last)/len(last):.0f}%, {sum(float(r['ext_return']) for r in last)/len(last):+.2f} | {sum(float(r['int_return']) for r in last)/st:.2f} | {100*g:.0f}% max of {len(ev)} | {m[-1]['itm_nodes']} |")
