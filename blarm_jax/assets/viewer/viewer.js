// The viewer page: the input video and animated_skinned.glb side by side, frame k of one beside key k of the other.
// `start` fills the page's state object (window.viewerState), which also lets a test drive and read the page.
import * as THREE from "three";
import {GLTFLoader} from "three/addons/loaders/GLTFLoader.js";
import {OrbitControls} from "three/addons/controls/OrbitControls.js";

const VIEW_AZIMUTH_DEG = 30;  // the preview's orbit camera
const VIEW_ELEVATION_DEG = 15;
const FOV_DEG = 40;
const FRAMING_SAMPLES = 16;  // frames whose skinned bounds frame the camera

const $ = (id) => document.getElementById(id);

function base64Bytes(text) {
  const raw = atob(text);
  const bytes = new Uint8Array(raw.length);
  for (let i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
  return bytes;
}

async function loadImages(urls) {
  return Promise.all(urls.map(async (url) => {
    const image = new Image();
    image.src = url;
    await image.decode();
    return image;
  }));
}

function say(text) {
  $("message").append(Object.assign(document.createElement("p"), {textContent: text}));
}

export async function start(data, state) {
  const frames = await loadImages(data.frames);
  const masks = data.fit ? await loadImages(data.fit.masks) : null;
  const video = $("video");
  [video.width, video.height] = data.frameSize;
  const videoContext = video.getContext("2d", {willReadFrequently: true});
  const toggles = {texture: true, weights: false, bones: false, ghost: false, silhouette: Boolean(data.fit)};
  let numFrames = data.numFrames;
  let rig = null;  // the loaded glTF and what the page made of it

  if (data.glb) rig = await loadRig(data, $("view"));
  if (rig && rig.numFrames !== data.numFrames) {
    say(`animated_skinned.glb has ${rig.numFrames} keys and the video ${data.numFrames} frames; ` +
        `the page shows the first ${Math.min(rig.numFrames, data.numFrames)}.`);
    numFrames = Math.min(rig.numFrames, data.numFrames);
  }

  const slider = $("slider");
  slider.max = String(numFrames - 1);
  const playButton = $("play");
  playButton.disabled = numFrames < 2;
  let playing = false;
  let playOrigin = {time: 0, frame: 0};

  function drawVideo(k) {
    videoContext.clearRect(0, 0, video.width, video.height);
    videoContext.drawImage(frames[k], 0, 0);
    if (masks && toggles.silhouette) videoContext.drawImage(masks[k], 0, 0);
  }

  function drawIou(k) {
    const plot = $("iou");
    const g = plot.getContext("2d");
    const iou = data.fit.iou;
    const pad = 6;
    const x = (i) => pad + (plot.width - 2 * pad) * (iou.length > 1 ? i / (iou.length - 1) : 0.5);
    const y = (v) => plot.height - pad - (plot.height - 2 * pad) * Math.min(Math.max(v, 0), 1);
    g.clearRect(0, 0, plot.width, plot.height);
    g.strokeStyle = "#ccc";
    g.beginPath();
    g.moveTo(pad, y(1)); g.lineTo(plot.width - pad, y(1));
    g.moveTo(pad, y(0)); g.lineTo(plot.width - pad, y(0));
    g.stroke();
    g.strokeStyle = "#c01e78";
    g.lineWidth = 2;
    g.beginPath();
    iou.forEach((v, i) => (i ? g.lineTo(x(i), y(v)) : g.moveTo(x(i), y(v))));
    g.stroke();
    g.lineWidth = 1;
    g.strokeStyle = "#222";
    g.beginPath();
    g.moveTo(x(k), pad); g.lineTo(x(k), plot.height - pad);
    g.stroke();
    $("iou-label").textContent = `silhouette IoU at frame ${k}: ${iou[k].toFixed(3)} ` +
        `(mean ${(iou.reduce((a, b) => a + b, 0) / iou.length).toFixed(3)})`;
  }

  function showFrame(k) {
    k = Math.min(Math.max(Math.round(k), 0), numFrames - 1);
    state.frame = k;
    slider.value = String(k);
    $("frame-label").textContent = `frame ${k} / ${numFrames - 1} (${(k / data.fps).toFixed(2)} s)`;
    drawVideo(k);
    state.videoFrame = k;
    if (data.fit) drawIou(k);
    if (rig) {
      rig.pose(k);
      state.rigFrame = k;
      rig.render();
    }
  }

  function tick(now) {
    if (!playing) return;
    const k = (playOrigin.frame + Math.floor((now - playOrigin.time) / 1000 * data.fps)) % numFrames;
    if (k !== state.frame) showFrame(k);
    requestAnimationFrame(tick);
  }

  function play() {
    if (playing || numFrames < 2) return;
    playing = true;
    state.playing = true;
    playButton.textContent = "pause";
    playOrigin = {time: performance.now(), frame: state.frame};
    requestAnimationFrame(tick);
  }

  function pause() {
    playing = false;
    state.playing = false;
    playButton.textContent = "play";
  }

  function setToggle(name, value) {
    if (!(name in toggles)) throw new Error(`no toggle ${name}`);
    toggles[name] = Boolean(value);
    $(`toggle-${name}`).checked = toggles[name];
    $("legend").hidden = !(toggles.weights && data.components.length);
    if (rig) rig.apply(toggles);
    showFrame(state.frame);
  }

  playButton.addEventListener("click", () => (playing ? pause() : play()));
  slider.addEventListener("input", () => { pause(); showFrame(Number(slider.value)); });
  for (const name of Object.keys(toggles)) {
    const box = $(`toggle-${name}`);
    box.checked = toggles[name];
    box.addEventListener("change", () => setToggle(name, box.checked));
  }
  document.addEventListener("keydown", (event) => {
    if (event.target instanceof HTMLInputElement && event.target.type !== "checkbox") return;
    if (event.key === " ") { event.preventDefault(); playing ? pause() : play(); }
    if (event.key === "ArrowRight") { pause(); showFrame((state.frame + 1) % numFrames); }
    if (event.key === "ArrowLeft") { pause(); showFrame((state.frame + numFrames - 1) % numFrames); }
  });
  if (!rig) {
    for (const name of ["texture", "weights", "bones", "ghost"]) $(`toggle-${name}`).disabled = true;
  } else {
    $("toggle-texture").disabled = !rig.hasAppearance;
    $("toggle-weights").disabled = !rig.hasWeights;
  }
  if (data.fit) {
    $("fit").hidden = false;
    $("silhouette-label").hidden = false;
  }
  const legend = $("legend");
  data.components.forEach((c, k) => {
    const item = document.createElement("span");
    const swatch = Object.assign(document.createElement("span"), {className: "swatch"});
    swatch.style.background = `rgb(${c.color.join(",")})`;
    item.append(swatch, `component ${k + 1} (${c.vertices} vertices)`);
    legend.append(item);
  });

  Object.assign(state, {
    numFrames, fps: data.fps, frame: 0, videoFrame: null, rigFrame: null, playing: false, toggles,
    missing: data.missing.map((m) => m.file), hasRig: Boolean(rig),
    play, pause, showFrame, setToggle,
    // jointWorld_j * inverseBind_j of every joint of the skin (column-major 4x4), at the frame shown.
    skinMatrices: () => (rig ? rig.skinMatrices() : []),
    // Renders now; resolves once the frame is on the canvas.
    renderNow: () => new Promise((resolve) => {
      if (rig) rig.render(true);
      requestAnimationFrame(() => resolve(true));
    }),
  });
  if (rig) rig.apply(toggles);
  showFrame(0);
  state.ready = true;
}

async function loadRig(data, canvas) {
  const buffer = base64Bytes(data.glb).buffer;
  const gltf = await new GLTFLoader().parseAsync(buffer, "");
  const model = gltf.scene;
  let skinned = null;
  model.traverse((o) => { if (o.isSkinnedMesh && !skinned) skinned = o; });
  if (!skinned || !gltf.animations.length) throw new Error("animated_skinned.glb holds no animated skin");
  const clip = gltf.animations[0];
  const keys = clip.tracks.map((track) => ({
    track, binding: new THREE.PropertyBinding(model, track.name), size: track.getValueSize()}));
  const numFrames = Math.min(...clip.tracks.map((t) => t.times.length));

  const renderer = new THREE.WebGLRenderer({canvas, antialias: true, preserveDrawingBuffer: true});
  renderer.setPixelRatio(1);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xffffff);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8a8a, 2.2));
  const camera = new THREE.PerspectiveCamera(FOV_DEG, 1, 0.01, 100);
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  sun.position.set(0.5, 1, 1);
  camera.add(sun);
  scene.add(camera, model);

  const geometry = skinned.geometry;
  const original = {material: skinned.material, color: geometry.getAttribute("color")};
  const hasAppearance = Boolean(original.material.map || original.material.vertexColors);
  const plain = new THREE.MeshStandardMaterial({color: 0xc8c8c8, roughness: 1, metalness: 0, side: THREE.DoubleSide});
  const painted = new THREE.MeshStandardMaterial({vertexColors: true, roughness: 1, metalness: 0,
                                                  side: THREE.DoubleSide});
  let weightColors = null;
  if (data.weightColors) {
    const rgb = base64Bytes(data.weightColors);
    if (rgb.length === 3 * geometry.getAttribute("position").count) {
      weightColors = new THREE.BufferAttribute(rgb, 3, true);
    }
  }
  const ghost = new THREE.Mesh(geometry, new THREE.MeshBasicMaterial({
    color: 0x3060c0, transparent: true, opacity: 0.18, depthWrite: false, side: THREE.DoubleSide}));
  ghost.visible = false;
  scene.add(ghost);

  const bones = skinned.skeleton.bones;
  const skeleton = new THREE.SkeletonHelper(bones[0]);
  skeleton.visible = false;
  scene.add(skeleton);
  const jointColors = new Float32Array(3 * bones.length);
  const jointColor = new THREE.Color();
  const rootJoints = bones.length - data.components.length;  // 1 when joint 0 is the root component's bone
  bones.forEach((bone, j) => {
    const component = data.components[j - rootJoints];
    if (component) jointColor.setRGB(...component.color.map((c) => c / 255), THREE.SRGBColorSpace);
    else jointColor.set(0x000000);
    jointColor.toArray(jointColors, 3 * j);
  });
  const jointGeometry = new THREE.BufferGeometry();
  jointGeometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(3 * bones.length), 3));
  jointGeometry.setAttribute("color", new THREE.BufferAttribute(jointColors, 3));
  const joints = new THREE.Points(jointGeometry, new THREE.PointsMaterial({
    size: 9, sizeAttenuation: false, vertexColors: true, depthTest: false}));
  joints.renderOrder = 2;
  joints.frustumCulled = false;
  joints.visible = false;
  scene.add(joints);

  function pose(k) {
    for (const {track, binding, size} of keys) binding.setValue(track.values, k * size);
    model.updateMatrixWorld(true);
  }

  // Frame the animation: the skinned bounds of evenly spaced frames, seen from the preview's direction.
  const bounds = new THREE.Box3();
  const samples = Math.min(numFrames, FRAMING_SAMPLES);
  for (let s = 0; s < samples; s++) {
    pose(Math.round(s * (numFrames - 1) / Math.max(samples - 1, 1)));
    skinned.computeBoundingBox();
    bounds.union(skinned.boundingBox);
  }
  const center = bounds.getCenter(new THREE.Vector3());
  const radius = Math.max(bounds.getSize(new THREE.Vector3()).length() / 2, 1e-6);
  const distance = 1.1 * radius / Math.sin(THREE.MathUtils.degToRad(FOV_DEG) / 2);
  const az = THREE.MathUtils.degToRad(VIEW_AZIMUTH_DEG);
  const el = THREE.MathUtils.degToRad(VIEW_ELEVATION_DEG);
  camera.position.set(center.x + distance * Math.cos(el) * Math.sin(az), center.y + distance * Math.sin(el),
                      center.z + distance * Math.cos(el) * Math.cos(az));
  camera.near = distance / 100;
  camera.far = distance * 10;
  camera.updateProjectionMatrix();
  camera.lookAt(center);
  const controls = new OrbitControls(camera, canvas);
  controls.target.copy(center);
  controls.update();

  let queued = false;
  function render(now) {
    if (!now) {
      if (!queued) { queued = true; requestAnimationFrame(() => render(true)); }
      return;
    }
    queued = false;
    const size = Math.max(1, Math.round(canvas.clientWidth));
    if (canvas.width !== size || canvas.height !== size) renderer.setSize(size, size, false);
    if (joints.visible) {
      const at = new THREE.Vector3();
      const positions = jointGeometry.getAttribute("position");
      bones.forEach((bone, j) => positions.setXYZ(j, ...bone.getWorldPosition(at).toArray()));
      positions.needsUpdate = true;
    }
    renderer.render(scene, camera);
  }
  controls.addEventListener("change", () => render());
  new ResizeObserver(() => render()).observe(canvas);

  function apply(toggles) {
    if (toggles.weights && weightColors) {
      geometry.setAttribute("color", weightColors);
      skinned.material = painted;
    } else {
      if (original.color) geometry.setAttribute("color", original.color);
      else geometry.deleteAttribute("color");
      skinned.material = toggles.texture && hasAppearance ? original.material : plain;
    }
    skeleton.visible = joints.visible = toggles.bones;
    ghost.visible = toggles.ghost;
    render();
  }

  function skinMatrices() {
    model.updateMatrixWorld(true);
    const {bones, boneInverses} = skinned.skeleton;
    return bones.map((bone, j) => new THREE.Matrix4().multiplyMatrices(bone.matrixWorld, boneInverses[j]).toArray());
  }

  return {numFrames, pose, render, apply, skinMatrices, hasAppearance, hasWeights: Boolean(weightColors)};
}
