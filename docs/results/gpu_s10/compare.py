"""Compare the `softforce reproduce` output folders of several runs (session 10, GPU determinism check).

Usage: python compare.py NAME=DIR [NAME=DIR ...]   (the first is the reference for the leaf diffs)
Prints, per run, the controller rows of results.json, then for each later run vs the first and for every
pair: results.json byte-for-byte (cmp) and leaf by leaf (timings_s left out), and which output files differ
(sha256 of every file but the plots). `leaf_diff` is also benchmarks/ab_reproduce.sh's comparison.
"""
import hashlib, json, os, sys

def flat(x, p=""):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from flat(v, f"{p}/{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from flat(v, f"{p}[{i}]")
    else:
        yield p, x

def leaf_diff(ra, rb):
    """(every leaf path, the paths that differ) of two results dicts, timings_s left out; NaN equals NaN."""
    fa, fb = ({k: v for k, v in flat(r) if not k.startswith("/timings_s/")} for r in (ra, rb))
    keys = sorted(set(fa) | set(fb))
    same = lambda x, y: x == y or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)  # noqa: E731
    return keys, [k for k in keys if k not in fa or k not in fb or not same(fa[k], fb[k])]

def load(d):
    try:
        return json.load(open(os.path.join(d, "results.json")))
    except Exception as e:  # a run that did not finish
        return None

def g(x, n=4):
    return "-" if x is None else (f"{x:.{n}g}" if isinstance(x, float) else str(x))

def rows(name, r):
    print(f"== {name}")
    if r is None:
        print("   no results.json"); return
    for task in ("sinusoid", "step"):
        for ref in ("old", "new"):
            for ctl, v in r.get(task, {}).get(ref, {}).items():
                extra = (f" trans={g(v.get('transition_mean'))} ss={g(v.get('steady_state_mse'))}" if task == "step" else "")
                print(f"   {task}/{ref} {ctl:6s} mse={g(v.get('mse'))}+-{g(v.get('mse_std'),2)} seeds={[g(s) for s in v.get('mse_seeds', [])]}"
                      f" failed={v.get('failed_trials')} lost={v.get('contact_losses')}{extra}")
    for var, v in r.get("ac_variants", {}).items():
        s = v.get("sinusoid", {}); t = v.get("step", {})
        print(f"   AC {var}: sin old {g(s.get('old',{}).get('mse'))} (fail {g(s.get('old',{}).get('fail_fraction'))})"
              f" new {g(s.get('new',{}).get('mse'))} (fail {g(s.get('new',{}).get('fail_fraction'))});"
              f" step old {g(t.get('old',{}).get('transition_mean'))} new {g(t.get('new',{}).get('transition_mean'))}")
    print("   verdicts:", {k: v.get("verdict") for k, v in r.get("findings", {}).items()})
    print("   timings_s:", {k: round(v, 1) if isinstance(v, (int, float)) else v for k, v in r.get("timings_s", {}).items()})

def hashes(d):
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            if f.endswith(".png"):
                continue
            p = os.path.join(root, f)
            out[os.path.relpath(p, d)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out

def compare(a, da, ra, b, db, rb):
    if ra is None or rb is None:
        print(f"-- {b} vs {a}: cannot compare (missing results.json)"); return
    same_bytes = open(os.path.join(da, "results.json"), "rb").read() == open(os.path.join(db, "results.json"), "rb").read()
    keys, diff = leaf_diff(ra, rb)
    fa, fb = dict(flat(ra)), dict(flat(rb))
    num = [abs(fa[k] - fb[k]) / max(abs(fa[k]), 1e-30) for k in diff
           if isinstance(fa.get(k), (int, float)) and isinstance(fb.get(k), (int, float)) and not isinstance(fa.get(k), bool)]
    print(f"-- {b} vs {a}: results.json bytes {'IDENTICAL' if same_bytes else 'differ'};"
          f" leaves without timings_s: {'EQUAL' if not diff else 'DIFFERENT'} ({len(keys)} leaves, {len(diff)} differ"
          + (f", max rel diff {max(num):.3g}" if num else "") + ")")
    for k in diff[:12]:
        print(f"     {k}: {fa.get(k, '<missing>')!r} vs {fb.get(k, '<missing>')!r}")
    ha, hb = hashes(da), hashes(db)
    files = sorted(set(ha) | set(hb))
    bad = [f for f in files if ha.get(f) != hb.get(f)]
    print(f"     files (no png): {len(files)}, differ: {len(bad)}: {bad[:40]}")

if __name__ == "__main__":
    runs = [a.split("=", 1) for a in sys.argv[1:]]
    res = {n: load(d) for n, d in runs}
    for n, _ in runs:
        rows(n, res[n])
    for i in range(len(runs)):
        for j in range(i + 1, len(runs)):
            (a, da), (b, db) = runs[i], runs[j]
            compare(a, da, res[a], b, db, res[b])
