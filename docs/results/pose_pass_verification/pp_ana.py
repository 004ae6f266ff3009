import json, sys, numpy as np
rows = json.load(open(sys.argv[1]))
def ok(x, d): return x is not None and x.get("add") is not None and np.isfinite(x["add"]) and x["add"] < 0.1 * d
n = len(rows); print(n, "queries")
base = sum(ok(r["base"], r["d"]) for r in rows); print("base", base)
keys = sorted({k for r in rows for k in r if k.startswith("pp")})
for k in keys:
    s = sum(ok(r.get(k, r["base"]), r["d"]) for r in rows)
    won = sum(ok(r.get(k, r["base"]), r["d"]) and not ok(r["base"], r["d"]) for r in rows)
    lost = sum(not ok(r.get(k, r["base"]), r["d"]) and ok(r["base"], r["d"]) for r in rows)
    # rule: take pass if its inliers >= base inliers * f
    print(f"{k:12s} {s:4d}  won {won:3d} lost {lost:3d}", " med s %.2f" % np.median([r[k]["s"] for r in rows if k in r and "s" in r[k]]) if any("s" in r.get(k, {}) for r in rows) else "")
# relative depth errors
for k in ["base", "pp", "pp_m", "pp2"]:
    ad = [r[k]["add"] / r["d"] for r in rows if k in r and np.isfinite(r[k]["add"])]
    print(k, "median add/d %.4f" % np.median(ad))
