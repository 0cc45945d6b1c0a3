// Reads an SPZ file with the web readers users have (spz-js, @spz-loader/core,
// GaussianSplats3D) and prints one JSON object: per reader, the splat count and the first
// splat's position, or the error. Usage: node spz_readers.mjs FILE NODE_MODULES_DIR
import fs from 'fs';
import path from 'path';
import { createRequire } from 'module';
import { pathToFileURL } from 'url';

const [file, modules] = process.argv.slice(2);
const bytes = new Uint8Array(fs.readFileSync(file));
const at = (rel) => pathToFileURL(path.join(modules, rel)).href;
const out = {};
const first = (n, p) => ({ n, p0: [p[0], p[1], p[2]] });

try {
  const { loadSpz } = await import(at('spz-js/dist/index.js'));
  const g = await loadSpz(bytes.slice());
  out['spz-js'] = g ? first(g.numPoints, g.positions) : 'error: refused (see its console message)';
} catch (e) { out['spz-js'] = `error: ${e.message}`; }

try {
  // the bundle's node path wants a 'module' shim it does not ship; its browser path runs the inlined wasm
  process.type = 'renderer';
  const core = createRequire(import.meta.url)(path.join(modules, '@spz-loader/core/dist/index.umd.cjs'));
  const g = await core.loadSpz(bytes.slice());
  out['@spz-loader/core'] = first(g.numPoints, g.positions);
} catch (e) { out['@spz-loader/core'] = `error: ${e.message}`; }
delete process.type;

try {
  globalThis.window = globalThis;  // the loader schedules with window.setTimeout
  const THREE = await import(at('three/build/three.module.js'));
  const G = await import(at('@mkkellogg/gaussian-splats-3d/build/gaussian-splats-3d.module.js'));
  const timer = setTimeout(() => { out.GaussianSplats3D = 'error: no answer in 20 s'; done(); }, 20000);
  try {
    const sb = await G.SpzLoader.loadFromFileData(bytes.slice(), 0, 0, false, 0);
    const v = new THREE.Vector3();
    sb.getSplatCenter(0, v);
    out.GaussianSplats3D = first(sb.getSplatCount(), [v.x, v.y, v.z]);
  } catch (e) { out.GaussianSplats3D = `error: ${e.message}`; }
  clearTimeout(timer);
} catch (e) { out.GaussianSplats3D = `error: ${e.message}`; }

function done() { console.log(JSON.stringify(out)); process.exit(0); }
done();
