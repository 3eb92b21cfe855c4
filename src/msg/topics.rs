//! Topic names and the schema texts of our CDR messages (also written to `schemas/mcap/`).

pub const ROBOT_OBS: &str = "/robot_obs";
pub const SCENE_OBS: &str = "/scene_obs";
pub const ACTIONS: &str = "/actions";
pub const REL_ACTIONS: &str = "/rel_actions";
pub const TF: &str = "/tf";
pub const LANGUAGE: &str = "/language";
pub const ANNOTATION: &str = "/language/annotation";

/// Metadata record names.
pub const META_RECORDING: &str = "calvin.recording";
pub const META_ANNOTATIONS: &str = "calvin.annotations";
/// Attachment names.
pub const ATT_STATISTICS: &str = "statistics.yaml";
pub const ATT_TASK_EMBEDDINGS: &str = "calvin/task_embeddings.json";

const SEP: &str =
    "================================================================================";

const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

/// `sensor_msgs/msg/JointState`: `name[]` = our field names, `position[]` = the values.
pub const JOINT_STATE: &str = "sensor_msgs/msg/JointState";

pub fn joint_state_schema() -> String {
    format!(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n{SEP}\n{HEADER}{SEP}\n{TIME}"
    )
}

/// `sensor_msgs/msg/Image`: the depth cameras (Rerun makes a DepthImage only of this).
pub const IMAGE: &str = "sensor_msgs/msg/Image";

pub fn image_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n{SEP}\n{HEADER}{SEP}\n{TIME}"
    )
}

/// One CALVIN language annotation, at the first frame of its window.
pub const ANNOTATION_TYPE: &str = "calvin_msgs/msg/Annotation";

pub fn annotation_schema() -> String {
    format!(
        "# One CALVIN language annotation (auto_lang_ann.npy), sent at its first frame.\n\
std_msgs/Header header\n\
string split\n\
string lang_folder\n\
int64 index          # position in auto_lang_ann.npy\n\
string task\n\
int32 task_id        # CALVIN's enumeration order, -1 if unknown\n\
string instruction\n\
int64 start          # CALVIN's raw indx start: frames [start, end)\n\
int64 end            # CALVIN's raw indx end (exclusive)\n\
float32[] embedding  # language.emb[index][0]\n\
{SEP}\n{HEADER}{SEP}\n{TIME}"
    )
}
