// three.js's BVHLoader on one file, as a web viewer reads it: each frame of its clip is
// played through an AnimationMixer and the named joints' lowest world height is printed
// (JSON), for tests/test_rigs.py. Node, with the npm `three` package on NODE_PATH's parent.
import fs from "fs";
import path from "path";
import { pathToFileURL } from "url";

const mods = process.env.THREE_MODULES;
const THREE = await import(pathToFileURL(path.join(mods, "three", "build", "three.module.js")));
const { BVHLoader } = await import(pathToFileURL(path.join(mods, "three", "examples", "jsm", "loaders", "BVHLoader.js")));
const [file, ...names] = process.argv.slice(2);
const result = new BVHLoader().parse(fs.readFileSync(file, "utf8"));
const root = result.skeleton.bones[0];
const scene = new THREE.Group();
scene.add(root);
const mixer = new THREE.AnimationMixer(root);
mixer.clipAction(result.clip).play();
const bones = names.map((n) => result.skeleton.bones.find((b) => b.name === n));
const frames = result.clip.tracks[0].times.length;
const dt = result.clip.duration / Math.max(frames - 1, 1);
const low = names.map(() => Infinity);
const v = new THREE.Vector3();
for (let f = 0; f < frames; f++) {
  mixer.setTime(f * dt);
  scene.updateMatrixWorld(true);
  bones.forEach((b, i) => { low[i] = Math.min(low[i], b.getWorldPosition(v).y); });
}
console.log(JSON.stringify({ frames, lowest: Object.fromEntries(names.map((n, i) => [n, low[i]])) }));
