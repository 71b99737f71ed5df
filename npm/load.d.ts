import type * as Single from "./ur2kid.js";

/** The exports of the build `load` picked (the threaded one has no WebGPU), its memory, and which it is. */
export type Build = typeof Single & { memory: WebAssembly.Memory; threaded: boolean };

/**
 * Loads and initialises the build that suits where it runs: the threaded CPU build in a Web
 * Worker of a cross-origin isolated page when the CPU will run (`backend` "cpu", or "auto"
 * without a hardware WebGPU adapter), else the one-thread build. `threads`: the pool's size
 * (default: the cores, at most 8).
 */
export function load(options?: { backend?: "auto" | "webgpu" | "cpu"; threads?: number }): Promise<Build>;
