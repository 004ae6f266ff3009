import json, sys, numpy as np
rows = json.load(open(sys.argv[1]))
ok = lambda x, d: x is not None and np.isfinite(x["add"]) and x["add"] < 0.1 * d
print(len(rows), "queries; base", sum(ok(r["base"], r["d"]) for r in rows),
      "oracle", sum(any(ok(c, r["d"]) for c in r["cands"]) or ok(r["base"], r["d"]) for r in rows))
def pick(r, key):
    cs = [c for c in r["cands"] if "v" in c]
    if not cs:
        return r["base"]
    best_inl = max(cs, key=lambda c: c["inl"])
    b = max(cs, key=key)
    return r["base"] if b is best_inl else b
rules = {
 "cc": lambda c: c["v"]["1.0"]["cc"],
 "cf": lambda c: c["v"]["1.0"]["cf"],
 "cc*inb": lambda c: c["v"]["1.0"]["cc"] * c["v"]["1.0"]["inb"],
 "inl*cc": lambda c: c["inl"] * c["v"]["1.0"]["cc"],
 "inl*cc^2": lambda c: c["inl"] * c["v"]["1.0"]["cc"] ** 2,
 "inl*cc^4": lambda c: c["inl"] * c["v"]["1.0"]["cc"] ** 4,
 "inl*cc^8": lambda c: c["inl"] * c["v"]["1.0"]["cc"] ** 8,
 "inl*cf^4": lambda c: c["inl"] * c["v"]["1.0"]["cf"] ** 4,
 "log inl+10cc": lambda c: np.log(max(c["inl"], 1)) + 10 * c["v"]["1.0"]["cc"],
 "log inl+20cc": lambda c: np.log(max(c["inl"], 1)) + 20 * c["v"]["1.0"]["cc"],
}
for name, key in rules.items():
    s = w = l = 0
    for r in rows:
        p = pick(r, key)
        a, b = ok(p, r["d"]), ok(r["base"], r["d"])
        s += a; w += a and not b; l += b and not a
    print(f"{name:14s} {s:4d} won {w:3d} lost {l:3d}")
# depth by verification scale: on base pose, scale with best cc / cf
for key in ("cc", "cf"):
    s = 0; errs = []
    for r in rows:
        v = r["base"].get("v")
        if not v:
            continue
        sc = max(v, key=lambda k: v[k][key])
        errs.append(float(sc))
    print(key, "chosen scale histogram", {k: errs.count(float(k)) for k in sorted(set(map(str, errs)))})
