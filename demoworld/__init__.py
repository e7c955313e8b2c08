"""A synthetic world written in NAVSIM/OpenScene's exact on-disk format (the project's embedded demo data).

``demoworld.dataset.write_demo_dataset(out)`` (``wam-cache demo-data``) writes

* ``navsim_logs/demo/<log>.pkl``: per-frame dicts with every key of an OpenScene log
  entry (all that navsim's loaders read) at 2 Hz: tokens (16 hex), µs timestamps, ego2global pose with the quaternion as
  [qw, qx, qy, qz] (small pitch and roll), ego_dynamic_state consistent with the poses, the driving
  command from the route as OpenScene derives it (lateral offset of the route point 20 m ahead, +-2 m),
  non-empty roadblock_ids, calibration for all 8 cameras, vehicle annotations;
* ``sensor_blobs/demo/<log>/CAM_*/<id>.jpg``: images rendered by pinhole projection of a 3-D scene
  (sky, ground with patches, a two-lane road along a smooth random curve with solid edge lines and a
  dashed centre line, roadside posts, buildings, other vehicles, stop gates and obstacles as 3-D boxes);
* ``navsim_devkit/navsim/planning/script/config/common/train_test_split/{demo_train,demo_test}.yaml`` and
  ``.../scene_filter/{demo_train,demo_test}.yaml``: split files in NAVSIM's YAML format, the test split
  held out by log, each scene filter listing its log_names (as navtrain does);
* ``demo_world.json``: the generator's parameters (``world``, and the events' constants under ``events``) and
  the split assignment (written first with ``complete: false`` and last with ``complete: true``).

With ``navtrain_style_images`` the train logs get image files only for the frames that are the current or a
history frame of some train scene, as NAVSIM's navtrain sensor download ships them (the test logs keep every
image: navtest is a filter over the test split, whose full sensor data NAVSIM's test download holds). The
logs still list every frame's camera paths, so the +4/+8 frames a Latent-WAM sample needs are missing files,
as with a real navtrain download. ``demo_world.json`` then records ``"navtrain_style_images": true``; the
key is absent for a world with every image, so such worlds keep the bytes they always had.

So ``OPENSCENE_DATA_ROOT=<out>`` and ``NAVSIM_DEVKIT_ROOT=<out>/navsim_devkit`` work as with real data.

Two worlds share the road, the rig and the renderer. In the default **events** world (``demoworld.events``) the
ego cruises at a constant speed per log and its next 4 s are shaped by what only the cameras show: stop gates
(red: brake to a stop before the barrier, wait, go on once green; green: drive through) and obstacles in the
ego lane (change to the left lane and back), besides the road's own curves; other vehicles are parked on
the shoulders. In the **cruise** world (``world="cruise"``, the first demo world) the ego drives in the right
lane with a smoothly varying speed, behind a lead vehicle in most logs, with oncoming traffic. In both the
road runs through alternating left and right curves, so every command except "unknown" occurs. Its pose is the rear axle
on the ground; the quaternion is composed as R_x(roll) R_y(pitch) R_z(yaw), which pyquaternion's yaw
inverts exactly, so the NAVSIM heading of every frame is the generator's intended heading. The ego moves
without side slip, so ego_dynamic_state = [v, 0, dv/dt, v^2 * kappa] in its own frame.

Deliberate differences from real data, all documented: images are ideal pinhole renders, so
``distortion`` is all zeros; there is no LiDAR (``lidar_path`` is None, as in NAVSIM's private test
data); ``map_location`` is "demo-synthetic" (no nuPlan map exists for it); ``traffic_lights`` lists the
events world's gates from 10 m behind to 100 m ahead as (gate id, is red), empty in the cruise world.
Everything is deterministic from ``seed`` (per-log generators are spawned from it, so the number of
worker processes does not matter).

Modules: ``world`` (the road, the ego's speed and path, the scene and the events' boxes of one log),
``events`` (the events world's gates and obstacles and the ego motion they cause), ``ego`` (the ego's state
per frame and the ground-truth labels), ``rig`` (the 8-camera rig), ``render`` (the camera images),
``log_writer`` (one log's images and pickle per ``LogJob``, in a process pool) and ``dataset`` (the whole
dataset: arguments, split files, ``demo_world.json``). The package imports ``cache`` (the sample contract, the
preprocessing), ``navsim_io`` (the camera channels of the format it writes) and ``wamcore``; no library module
imports it (``wam-cache demo-data`` loads it lazily).
"""
