// Independent evaluator of animated glTF files for the tests: three.js positions every vertex at given times.
//
// Usage: node threejs_bake.mjs MODEL.(glb|gltf) REQUEST.json
// REQUEST: {"clips": [{"clip": <animation index or null for the rest pose>, "times": [seconds, ...]}, ...]}
// Prints JSON: {"meshes": [{"node", "mesh", "primitive", "count", "skinned"}, ...] in scene traversal order,
//               "results": [{"clip", "duration", "frames": [[x, y, z, ... of every mesh in order], ...]}, ...]}
// Positions are world space. External buffers are inlined as data: URIs; images, textures and materials are
// dropped (geometry does not depend on them and there is no image decoder under node).

import fs from 'node:fs';
import path from 'node:path';
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

// three's FileLoader reports progress with the browser's ProgressEvent while it fetches the data: URIs.
if (globalThis.ProgressEvent === undefined) {
  globalThis.ProgressEvent = class ProgressEvent extends Event {
    constructor(type, init = {}) {
      super(type);
      Object.assign(this, init);
    }
  };
}

const GLB_MAGIC = 0x46546c67;
const CHUNK_JSON = 0x4e4f534a;
const CHUNK_BIN = 0x004e4942;

function readDocument(file) {
  const bytes = fs.readFileSync(file);
  if (bytes.length >= 12 && bytes.readUInt32LE(0) === GLB_MAGIC) {
    let json = null;
    let bin = null;
    let offset = 12;
    const total = bytes.readUInt32LE(8);
    while (offset + 8 <= total) {
      const length = bytes.readUInt32LE(offset);
      const type = bytes.readUInt32LE(offset + 4);
      const body = bytes.subarray(offset + 8, offset + 8 + length);
      if (type === CHUNK_JSON) json = JSON.parse(body.toString('utf8'));
      if (type === CHUNK_BIN) bin = body;
      offset += 8 + length;
    }
    return { json, bin };
  }
  return { json: JSON.parse(bytes.toString('utf8')), bin: null };
}

function inlineBuffers(json, bin, folder) {
  for (const buffer of json.buffers || []) {
    let data;
    if (buffer.uri === undefined) data = bin;
    else if (buffer.uri.startsWith('data:')) continue;
    else data = fs.readFileSync(path.join(folder, decodeURIComponent(buffer.uri)));
    buffer.uri = 'data:application/octet-stream;base64,' + Buffer.from(data).toString('base64');
  }
  delete json.images;
  delete json.textures;
  delete json.samplers;
  delete json.materials;
  for (const mesh of json.meshes || []) {
    for (const primitive of mesh.primitives) delete primitive.material;
  }
  return json;
}

function parse(json) {
  const text = new TextEncoder().encode(JSON.stringify(json));
  return new Promise((resolve, reject) => {
    new GLTFLoader().parse(text.buffer, '', resolve, reject);
  });
}

function traverseMeshes(scene, parser) {
  const meshes = [];
  scene.traverse((object) => {
    if (!object.isMesh) return;
    const own = parser.associations.get(object) || {};
    const parent = object.parent ? parser.associations.get(object.parent) || {} : {};
    const node = own.nodes !== undefined ? own.nodes : parent.nodes;
    meshes.push({ object, node, mesh: own.meshes, primitive: own.primitives });
  });
  return meshes;
}

function normalizeQuaternions(scene) {
  scene.traverse((object) => object.quaternion.normalize());
}

function positions(scene, meshes) {
  scene.updateMatrixWorld(true);
  const out = [];
  const v = new THREE.Vector3();
  for (const { object } of meshes) {
    const count = object.geometry.attributes.position.count;
    for (let i = 0; i < count; i++) {
      object.getVertexPosition(i, v);
      v.applyMatrix4(object.matrixWorld);
      out.push(v.x, v.y, v.z);
    }
  }
  return out;
}

async function main() {
  const [file, requestFile] = process.argv.slice(2);
  const request = JSON.parse(fs.readFileSync(requestFile, 'utf8'));
  const { json, bin } = readDocument(file);
  const gltf = await parse(inlineBuffers(json, bin, path.dirname(file)));
  const scene = gltf.scene;
  const meshes = traverseMeshes(scene, gltf.parser);
  const results = [];
  for (const { clip, times } of request.clips) {
    const frames = [];
    if (clip === null || clip === undefined) {
      for (let k = 0; k < times.length; k++) frames.push(positions(scene, meshes));
      results.push({ clip: null, duration: 0, frames });
      continue;
    }
    const animation = gltf.animations[clip];
    const mixer = new THREE.AnimationMixer(scene);
    const action = mixer.clipAction(animation);
    // Play once and hold the last pose, so a time at the clip's end is its last key, not a wrap to 0.
    action.setLoop(THREE.LoopOnce, 1);
    action.clampWhenFinished = true;
    for (const t of times) {
      action.reset();
      action.play();
      mixer.setTime(t);
      normalizeQuaternions(scene);
      frames.push(positions(scene, meshes));
    }
    action.stop();
    mixer.uncacheRoot(scene);
    results.push({ clip, duration: animation.duration, frames });
  }
  const meshInfo = meshes.map(({ object, node, mesh, primitive }) => ({
    node: node === undefined ? null : node,
    mesh: mesh === undefined ? null : mesh,
    primitive: primitive === undefined ? null : primitive,
    count: object.geometry.attributes.position.count,
    skinned: Boolean(object.isSkinnedMesh),
  }));
  process.stdout.write(JSON.stringify({ meshes: meshInfo, results }));
}

main().catch((error) => {
  process.stderr.write(String(error && error.stack ? error.stack : error) + '\n');
  process.exit(1);
});
