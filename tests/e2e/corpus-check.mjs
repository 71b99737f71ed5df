// The bad-input corpus through the JavaScript API, the same checks under node and in a page
// (corpus.mjs runs both): Matcher.extract, Index.add and probeImage give each case of
// tests/corpus/out/cases.json its outcome, errors are Error objects with a message, and no
// case traps the wasm module (a trap would fail every later call).
export async function checkCorpus({ probeImage, Index }, matcher, cases, bytesOf) {
  const wrong = [];
  const index = matcher.createIndex();
  let added = 0;
  const refusedByHeader = /16384|max-pixels|at least 32/;
  for (const c of cases) {
    const bytes = await bytesOf(c.name);
    let f = null;
    let err = null;
    try { f = await matcher.extract(bytes); } catch (e) { err = e; }
    const message = err ? String(err?.message ?? err) : "";
    if (err && (!(err instanceof Error) || !message.trim() || /unreachable|RuntimeError|panicked/i.test(message))) {
      wrong.push(`${c.name}: not a clear error: ${message || String(err)}`);
    }
    if (c.outcome === "ok") {
      if (err) { wrong.push(`${c.name}: expected features, got: ${message}`); continue; }
      const n = f.keypoints.length / 2;
      if (f.width !== c.width || f.height !== c.height || n < c.min_keypoints || n > c.max_keypoints) {
        wrong.push(`${c.name}: ${f.width}x${f.height} with ${n} keypoints; expected ${c.width}x${c.height} with ${c.min_keypoints}..=${c.max_keypoints}`);
      }
    } else if (c.outcome === "error") {
      if (!err) wrong.push(`${c.name}: expected an error saying "${c.reason}", got features`);
      else if (!message.includes(c.reason)) wrong.push(`${c.name}: the error "${message}" does not say "${c.reason}"`);
      if (refusedByHeader.test(c.reason)) {
        try { probeImage(bytes); wrong.push(`${c.name}: probeImage accepted it`); } catch { /* refused, as it must */ }
      }
    }
    // The index takes what extracts (as features) and refuses the rest (as bytes), unchanged.
    try {
      await index.add(c.name, err ? bytes : f);
      added++;
      if (err) wrong.push(`${c.name}: index.add took a photo extract refused`);
    } catch (e) {
      if (!err) wrong.push(`${c.name}: index.add refused its features: ${e.message}`);
    }
  }
  if (index.size !== added) wrong.push(`the index holds ${index.size} photos after ${added} were added`);
  const back = Index.fromBytes(index.toBytes(), matcher);
  if (back.size !== added) wrong.push(`the index read back holds ${back.size} photos, not ${added}`);
  return { wrong, added };
}
