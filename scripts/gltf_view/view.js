// Loads /model.glb with three.js's GLTFLoader, sets the animation mixer to keyframes of one
// clip, and for each keyframe posts to /result the skinned (and morphed) vertex positions in
// world space (SkinnedMesh.getVertexPosition) and a PNG of the rendered frame. Query string:
// clip (index or name), frames (comma-separated keyframe indices), width, height; optional camera=x,y,z,fov
// (a fixed camera at that world point, metres, looking along -z with y up, vertical field of view in
// degrees; default: framed on the mesh from the front) and unlit=1 (each mesh shows its material's base
// colour and texture as they are, no light: a MeshBasicMaterial with the file's map, for colour checks).
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const params = new URLSearchParams(location.search);
const width = Number(params.get("width") || 480);
const height = Number(params.get("height") || 640);

async function post(path, body) {
  await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
}

function findClip(animations, key) {
  const clip = /^\d+$/.test(key) ? animations[Number(key)] : THREE.AnimationClip.findByName(animations, key);
  if (!clip) throw new Error(`no animation ${key}; the file has ${animations.map((a) => a.name).join(", ")}`);
  return clip;
}

function findSkinnedMesh(root) {
  let found = null;
  root.traverse((object) => { if (object.isSkinnedMesh && !found) found = object; });
  if (!found) throw new Error("the file has no skinned mesh");
  return found;
}

function skinnedPositions(mesh) {
  const count = mesh.geometry.attributes.position.count;
  const positions = new Float32Array(count * 3);
  const vertex = new THREE.Vector3();
  for (let i = 0; i < count; i++) {
    mesh.getVertexPosition(i, vertex);
    mesh.localToWorld(vertex);
    positions.set([vertex.x, vertex.y, vertex.z], i * 3);
  }
  return positions;
}

function makeStage() {
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setSize(width, height);
  renderer.setClearColor(0xf2f2f2);
  document.body.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x555555, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  sun.position.set(1.5, 3, 4);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(30, width / height, 0.05, 50);
  return { renderer, scene, camera };
}

function fixedCamera(camera, spec) {
  const [x, y, z, fov] = spec.split(",").map(Number);
  camera.fov = fov;
  camera.updateProjectionMatrix();
  camera.position.set(x, y, z);
  camera.lookAt(x, y, z - 1);
}

function makeUnlit(root) {
  root.traverse((object) => {
    if (object.isMesh) object.material = new THREE.MeshBasicMaterial({ map: object.material.map, color: object.material.color });
  });
}

function frameCamera(camera, positions) {
  const box = new THREE.Box3().setFromArray(positions);
  const centre = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3());
  const distance = 1.15 * Math.max(size.y, size.x * height / width) / (2 * Math.tan(THREE.MathUtils.degToRad(15)));
  camera.position.set(centre.x, centre.y, centre.z + distance + size.z / 2);
  camera.lookAt(centre);
}

async function main() {
  const gltf = await new GLTFLoader().loadAsync("/model.glb");
  const stage = makeStage();
  stage.scene.add(gltf.scene);
  const clip = findClip(gltf.animations, params.get("clip") || "0");
  const mesh = findSkinnedMesh(gltf.scene);
  mesh.frustumCulled = false;
  if (params.get("unlit") === "1") makeUnlit(gltf.scene);
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const action = mixer.clipAction(clip);
  action.setLoop(THREE.LoopOnce, 1);
  action.clampWhenFinished = true;
  action.play();
  const times = clip.tracks[0].times;
  for (const frame of (params.get("frames") || "0").split(",").map(Number)) {
    mixer.setTime(times[frame]);
    gltf.scene.updateMatrixWorld(true);
    const positions = skinnedPositions(mesh);
    if (params.get("camera")) fixedCamera(stage.camera, params.get("camera"));
    else frameCamera(stage.camera, positions);
    stage.renderer.render(stage.scene, stage.camera);
    await post("/result", {
      clip: clip.name, frame, time: times[frame], vertices: Array.from(positions),
      morphInfluences: Array.from(mesh.morphTargetInfluences || []),
      png: stage.renderer.domElement.toDataURL("image/png"),
    });
  }
  await post("/done", {});
}

main().catch((error) => post("/error", { message: String(error && error.stack || error) }));
