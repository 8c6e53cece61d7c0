// Evaluates an animated GLB in three.js (an independent glTF client): vertex positions at given times.
// Usage: node tests/tools/threejs_skinned.mjs INPUT.glb TIMES_JSON OUTPUT.json [CLIP_INDEX]
//   TIMES_JSON: a JSON array of times in seconds, e.g. "[0, 0.0416]".
// Output JSON: {"clips": [{name, duration}], "meshes": [{"name", "skinned", "numVertices",
//   "frames": [[x0, y0, z0, x1, ...] per time]}]} with world-space positions (morph targets and skinning applied).
// Images are dropped before parsing (node has no image decoder); geometry and animation are untouched.
import fs from 'node:fs';
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

function stripImagesFromGlb(buf) {
  const view = new DataView(buf.buffer, buf.byteOffset, buf.byteLength);
  if (view.getUint32(0, true) !== 0x46546c67) throw new Error('not a GLB file');
  let offset = 12;
  let json = null;
  let bin = null;
  while (offset < buf.byteLength) {
    const length = view.getUint32(offset, true);
    const type = view.getUint32(offset + 4, true);
    const data = buf.subarray(offset + 8, offset + 8 + length);
    if (type === 0x4e4f534a) json = JSON.parse(new TextDecoder().decode(data));
    else if (type === 0x004e4942) bin = data;
    offset += 8 + length;
  }
  delete json.images;
  delete json.textures;
  delete json.samplers;
  for (const material of json.materials || []) {
    if (material.pbrMetallicRoughness) {
      delete material.pbrMetallicRoughness.baseColorTexture;
      delete material.pbrMetallicRoughness.metallicRoughnessTexture;
    }
    delete material.normalTexture;
    delete material.occlusionTexture;
    delete material.emissiveTexture;
  }
  const enc = new TextEncoder().encode(JSON.stringify(json));
  const jsonLen = Math.ceil(enc.length / 4) * 4;
  const binLen = bin ? Math.ceil(bin.length / 4) * 4 : 0;
  const total = 12 + 8 + jsonLen + (bin ? 8 + binLen : 0);
  const out = new Uint8Array(total);
  const ov = new DataView(out.buffer);
  ov.setUint32(0, 0x46546c67, true);
  ov.setUint32(4, 2, true);
  ov.setUint32(8, total, true);
  ov.setUint32(12, jsonLen, true);
  ov.setUint32(16, 0x4e4f534a, true);
  out.fill(0x20, 20, 20 + jsonLen);
  out.set(enc, 20);
  if (bin) {
    ov.setUint32(20 + jsonLen, binLen, true);
    ov.setUint32(24 + jsonLen, 0x004e4942, true);
    out.set(bin, 28 + jsonLen);
  }
  return out.buffer;
}

const [input, timesJson, output, clipArg] = process.argv.slice(2);
const times = JSON.parse(timesJson);
const arrayBuffer = stripImagesFromGlb(new Uint8Array(fs.readFileSync(input)));

new GLTFLoader().parse(arrayBuffer, '', (gltf) => {
  const scene = gltf.scene;
  const meshes = [];
  scene.traverse((obj) => { if (obj.isMesh) meshes.push(obj); });
  const mixer = new THREE.AnimationMixer(scene);
  const clip = gltf.animations[clipArg === undefined ? 0 : Number(clipArg)];
  let action = null;
  if (clip) {
    // Play once and hold the last pose: a repeating action wraps t == duration back to t = 0.
    action = mixer.clipAction(clip);
    action.setLoop(THREE.LoopOnce, 1);
    action.clampWhenFinished = true;
    action.play();
  }
  const results = meshes.map((m) => ({ name: m.name, skinned: !!m.isSkinnedMesh,
    numVertices: m.geometry.attributes.position.count, frames: [] }));
  const v = new THREE.Vector3();
  for (const t of times) {
    if (action) action.reset().play();  // a finished (clamped) action is paused: restart it for every time
    mixer.setTime(t);
    scene.updateMatrixWorld(true);
    meshes.forEach((mesh, i) => {
      const n = mesh.geometry.attributes.position.count;
      const flat = new Array(3 * n);
      for (let j = 0; j < n; j++) {
        mesh.getVertexPosition(j, v);
        v.applyMatrix4(mesh.matrixWorld);
        flat[3 * j] = v.x; flat[3 * j + 1] = v.y; flat[3 * j + 2] = v.z;
      }
      results[i].frames.push(flat);
    });
  }
  fs.writeFileSync(output, JSON.stringify({
    clips: gltf.animations.map((c) => ({ name: c.name, duration: c.duration })), meshes: results }));
}, (err) => { console.error(String(err)); process.exit(1); });
