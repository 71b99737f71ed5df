// The package's load() in a bundled module worker: on the cross-origin isolated test server,
// the threaded build on the CPU.
import { load } from "ur2kid/load";
import weightsUrl from "ur2kid/weights?url";

onmessage = async ({ data: { a, b } }) => {
  try {
    const ur2kid = await load({ backend: "cpu" });
    const matcher = await ur2kid.Matcher.create({ weights: weightsUrl, backend: "cpu", maxSize: 512 });
    const r = await matcher.match(a, b);
    postMessage({ threaded: ur2kid.threaded, threads: matcher.threads, inliers: r.numInliers });
  } catch (e) {
    postMessage({ error: String(e.message || e) });
  }
};
