# One CALVIN language annotation (auto_lang_ann.npy), sent at its first frame.
std_msgs/Header header
string split
string lang_folder
int64 index          # position in auto_lang_ann.npy
string task
int32 task_id        # CALVIN's enumeration order, -1 if unknown
string instruction
int64 start          # CALVIN's raw indx start: frames [start, end)
int64 end            # CALVIN's raw indx end (exclusive)
float32[] embedding  # language.emb[index][0]
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
