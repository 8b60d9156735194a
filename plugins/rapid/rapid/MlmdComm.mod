MODULE MlmdComm
    ! mlmd <-> IRB120 link: the communication task (protocol version 1).
    ! The frames, codes and rules are those of docs/protocol.md in the mlmd sources;
    ! this module must agree with it. Load it into a SEMISTATIC background task
    ! (T_MLMD) that shares nothing with the robot but the PERS queue below; load
    ! MlmdMotion.mod into the motion task T_ROB1. See docs/rapid_install.md.
    !
    ! Frames are little-endian (PackRawBytes/UnpackRawBytes without \Network) and at
    ! most 1024 bytes: u32 length, u16 type, u16 reserved, u32 seq, payload.
    ! When the PC is lost (connection closed, or no frame for the heartbeat timeout)
    ! the robot is stopped and its path and queue are cleared.

    ! ---------------------------------------------------------------- settings
    CONST string MLMD_ADDRESS:="192.168.125.1";
    CONST num MLMD_PORT:=11000;
    CONST string MLMD_MOTION_TASK:="T_ROB1";
    ! IRB120 axis ranges (deg) and maximum speeds (deg/s), ABB's figures
    CONST num MLMD_LIM_LO{6}:=[-165,-110,-110,-160,-120,-400];
    CONST num MLMD_LIM_HI{6}:=[165,110,70,160,120,400];
    CONST num MLMD_MAX_SPEED{6}:=[250,250,250,320,320,420];
    CONST num MLMD_SPEED_TOL:=1.02;

    ! ---------------------------------------------------------------- protocol
    CONST num MLMD_VERSION:=1;
    CONST num MLMD_CAP:=16;
    CONST num T_HELLO:=1;
    CONST num T_POINT:=2;
    CONST num T_GRIPPER:=3;
    CONST num T_STOP:=4;
    CONST num T_HEARTBEAT:=5;
    CONST num T_HELLO_ACK:=129;
    CONST num T_ACK:=130;
    CONST num T_BUSY:=131;
    CONST num T_DONE:=132;
    CONST num T_STATUS:=133;
    CONST num T_ERROR:=134;
    CONST num E_BAD_FRAME:=1;
    CONST num E_BAD_VERSION:=2;
    CONST num E_NOT_READY:=3;
    CONST num E_JOINT_LIMIT:=4;
    CONST num E_SPEED_LIMIT:=5;
    CONST num E_SEQUENCE:=6;
    CONST num E_MOTION_FAULT:=7;
    CONST num S_IDLE:=0;
    CONST num S_MOVING:=1;
    CONST num S_STOPPED:=2;
    CONST num S_FAULT:=3;
    CONST num F_FINE:=1;

    ! ---------------------------------------------------------------- shared queue
    ! The same declarations are in MlmdComm.mod and MlmdMotion.mod: PERS data of one
    ! name is one value shared by both tasks. A ring of MLMD_CAP slots; MlmdComm writes
    ! slots and mlmdQPut, MlmdMotion executes them and writes mlmdQTaken. Each counter
    ! has one writer; both are set to 0 by every stop (see MlmdComm RequestStop).
    PERS num mlmdQKind{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQJoint{16,6}:=[[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0]];
    PERS num mlmdQTime{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQFine{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQClosed{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQDwell{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS dnum mlmdQSeq{16}:=[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0];
    PERS num mlmdQPut:=0;
    PERS num mlmdQTaken:=0;
    PERS dnum mlmdLastDone:=0;
    PERS num mlmdState:=0;
    PERS dnum mlmdFaultSeq:=0;
    PERS num mlmdFaultCode:=0;
    PERS num mlmdStopReq:=0;
    PERS num mlmdStopAck:=0;
    PERS dnum mlmdBootId:=0;
    ! ---------------------------------------------------------------- end shared
    ! ---------------------------------------------------------------- task data
    VAR socketdev server;
    VAR socketdev client;
    VAR rawbytes rxHead;
    VAR rawbytes rxBody;
    VAR rawbytes tx;
    VAR errnum ERR_MLMD_LOST:=-1;
    VAR bool helloDone:=FALSE;
    VAR bool stopped:=FALSE;
    VAR bool faultSent:=FALSE;
    VAR bool timedOut:=FALSE;
    VAR num hbTimeout:=5;
    VAR clock silence;
    VAR dnum lastAccepted:=0;
    VAR num reportedTaken:=0;
    VAR num plannedEnd{6};
    VAR num rxType:=0;
    VAR dnum rxSeq:=0;
    VAR dnum rxLen:=0;

    PROC main()
        ! A SEMISTATIC task starts here at every controller restart: a new boot id,
        ! and whatever the motion task held before the restart is dropped.
        BookErrNo ERR_MLMD_LOST;
        mlmdBootId:=mlmdBootId+1;
        IF mlmdBootId>4000000000 mlmdBootId:=1;
        lastAccepted:=0;
        RequestStop;
        mlmdLastDone:=0;
        stopped:=FALSE;
        SocketCreate server;
        SocketBind server,MLMD_ADDRESS,MLMD_PORT;
        SocketListen server;
        WHILE TRUE DO
            SocketAccept server,client\Time:=WAIT_MAX;
            Serve;
            SocketClose client;
            LosePc;
        ENDWHILE
    ERROR
        IF ERRNO=ERR_SOCK_CLOSED OR ERRNO=ERR_SOCK_TIMEOUT THEN
            SocketClose client;
            LosePc;
            RETRY;
        ENDIF
    ENDPROC

    ! One PC connection: read frames, answer them, report DONEs, watch the heartbeat.
    PROC Serve()
        helloDone:=FALSE;
        faultSent:=FALSE;
        hbTimeout:=5;
        reportedTaken:=mlmdQTaken;
        ClkReset silence;
        ClkStart silence;
        WHILE TRUE DO
            ReportProgress;
            ReadFrame;
            IF timedOut THEN
                IF ClkRead(silence)>hbTimeout RETURN;
            ELSE
                ClkReset silence;
                ClkStart silence;
                Handle;
            ENDIF
        ENDWHILE
    ERROR
        ! the PC closed the link, broke it, or sent a stream we cannot frame
        IF ERRNO=ERR_SOCK_CLOSED OR ERRNO=ERR_SOCK_TIMEOUT OR ERRNO=ERR_MLMD_LOST RETURN;
        RAISE;
    ENDPROC

    ! Read one frame into rxType, rxSeq, rxLen and rxBody; timedOut if none is there.
    PROC ReadFrame()
        VAR num phase:=1;
        timedOut:=FALSE;
        SocketReceive client\RawData:=rxHead\ReadNoOfBytes:=4\Time:=0.05;
        UnpackRawBytes rxHead,1,rxLen\IntX:=UDINT;
        IF rxLen<8 OR rxLen>1020 THEN
            SendError 0,E_BAD_FRAME,"frame length out of range";
            RAISE ERR_MLMD_LOST;
        ENDIF
        phase:=2;
        ! the rest of a split frame may take a while; a heartbeat timeout is the limit
        SocketReceive client\RawData:=rxBody\ReadNoOfBytes:=DnumToNum(rxLen)\Time:=hbTimeout;
        UnpackRawBytes rxBody,1,rxType\IntX:=UINT;
        UnpackRawBytes rxBody,5,rxSeq\IntX:=UDINT;
    ERROR
        IF ERRNO=ERR_SOCK_TIMEOUT AND phase=1 THEN
            timedOut:=TRUE;
            RETURN;
        ENDIF
        RAISE;
    ENDPROC

    PROC Handle()
        IF rxType=T_HELLO THEN
            OnHello;
        ELSEIF NOT helloDone THEN
            SendError rxSeq,E_NOT_READY,"send HELLO first";
        ELSEIF rxType=T_HEARTBEAT THEN
            IF PayloadIs(0) SendStatus rxSeq;
        ELSEIF rxType=T_STOP THEN
            IF PayloadIs(0) THEN
                RequestStop;
                SendAck rxSeq;
            ENDIF
        ELSEIF rxType=T_POINT THEN
            IF PayloadIs(32) OnPoint;
        ELSEIF rxType=T_GRIPPER THEN
            IF PayloadIs(8) OnGripper;
        ELSE
            SendError rxSeq,E_BAD_FRAME,"unknown frame type "+NumToStr(rxType,0);
        ENDIF
    ENDPROC

    FUNC bool PayloadIs(num size)
        IF DnumToNum(rxLen)-8<>size THEN
            SendError rxSeq,E_BAD_FRAME,"payload is "+NumToStr(DnumToNum(rxLen)-8,0)+" bytes, expected "+NumToStr(size,0);
            RETURN FALSE;
        ENDIF
        RETURN TRUE;
    ENDFUNC

    PROC OnHello()
        VAR num version;
        VAR dnum timeoutMs;
        IF NOT PayloadIs(8) RETURN;
        UnpackRawBytes rxBody,9,version\IntX:=UINT;
        UnpackRawBytes rxBody,13,timeoutMs\IntX:=UDINT;
        IF version<>MLMD_VERSION THEN
            SendError rxSeq,E_BAD_VERSION,"controller speaks version 1, PC sent "+NumToStr(version,0);
            RAISE ERR_MLMD_LOST;
        ENDIF
        hbTimeout:=DnumToNum(timeoutMs)/1000;
        IF hbTimeout<0.05 hbTimeout:=0.05;
        IF hbTimeout>10 hbTimeout:=10;
        helloDone:=TRUE;
        IF stopped AND Depth()=0 stopped:=FALSE;
        Header T_HELLO_ACK,rxSeq,44;
        PackRawBytes MLMD_VERSION,tx,13\IntX:=UINT;
        PackRawBytes MLMD_CAP,tx,15\IntX:=UINT;
        PackRawBytes mlmdBootId,tx,17\IntX:=UDINT;
        PackRawBytes lastAccepted,tx,21\IntX:=UDINT;
        PackRawBytes mlmdLastDone,tx,25\IntX:=UDINT;
        PackRawBytes Depth(),tx,29\IntX:=UINT;
        PackRawBytes StateNow(),tx,31\IntX:=UINT;
        PackJoints 33;
        SocketSend client\RawData:=tx;
    ENDPROC

    PROC OnPoint()
        VAR num target{6};
        VAR num duration;
        VAR dnum flags;
        VAR num slot;
        VAR num i;
        FOR i FROM 1 TO 6 DO
            UnpackRawBytes rxBody,9+4*(i-1),target{i}\Float4;
        ENDFOR
        UnpackRawBytes rxBody,33,duration\Float4;
        UnpackRawBytes rxBody,37,flags\IntX:=UDINT;
        IF rxSeq<=lastAccepted THEN
            Refuse E_SEQUENCE,"seq not above the last accepted";
            RETURN;
        ENDIF
        IF duration<=0 OR duration>300 THEN
            Refuse E_BAD_FRAME,"duration outside (0, 300] s";
            RETURN;
        ENDIF
        FOR i FROM 1 TO 6 DO
            IF target{i}<MLMD_LIM_LO{i} OR target{i}>MLMD_LIM_HI{i} THEN
                Refuse E_JOINT_LIMIT,"axis "+NumToStr(i,0)+" target "+NumToStr(target{i},2)+" deg out of range";
                RETURN;
            ENDIF
            IF Abs(target{i}-plannedEnd{i})/duration>MLMD_MAX_SPEED{i}*MLMD_SPEED_TOL THEN
                Refuse E_SPEED_LIMIT,"axis "+NumToStr(i,0)+" too fast";
                RETURN;
            ENDIF
        ENDFOR
        IF QueueFull() RETURN;
        slot:=(mlmdQPut MOD MLMD_CAP)+1;
        mlmdQKind{slot}:=1;
        FOR i FROM 1 TO 6 DO
            mlmdQJoint{slot,i}:=target{i};
            plannedEnd{i}:=target{i};
        ENDFOR
        mlmdQTime{slot}:=duration;
        mlmdQFine{slot}:=0;
        IF BitAndDnum(flags,1)=1 mlmdQFine{slot}:=1;
        Publish slot;
    ENDPROC

    PROC OnGripper()
        VAR num closed;
        VAR num dwell;
        VAR num slot;
        UnpackRawBytes rxBody,9,closed\IntX:=UINT;
        UnpackRawBytes rxBody,13,dwell\Float4;
        IF rxSeq<=lastAccepted THEN
            Refuse E_SEQUENCE,"seq not above the last accepted";
            RETURN;
        ENDIF
        IF (closed<>0 AND closed<>1) OR dwell<0 OR dwell>10 THEN
            Refuse E_BAD_FRAME,"closed must be 0/1, dwell 0..10 s";
            RETURN;
        ENDIF
        IF QueueFull() RETURN;
        slot:=(mlmdQPut MOD MLMD_CAP)+1;
        mlmdQKind{slot}:=2;
        mlmdQClosed{slot}:=closed;
        mlmdQDwell{slot}:=dwell;
        Publish slot;
    ENDPROC

    ! BUSY when full. Counted against what was reported, so that a slot is never
    ! overwritten before its DONE has gone out.
    FUNC bool QueueFull()
        ReportProgress;
        IF mlmdQPut-reportedTaken>=MLMD_CAP THEN
            Header T_BUSY,rxSeq,4;
            PackRawBytes Depth(),tx,13\IntX:=UINT;
            PackRawBytes MLMD_CAP,tx,15\IntX:=UINT;
            SocketSend client\RawData:=tx;
            RETURN TRUE;
        ENDIF
        RETURN FALSE;
    ENDFUNC

    PROC Publish(num slot)
        mlmdQSeq{slot}:=rxSeq;
        ! the slot is complete before the motion task can see it
        mlmdQPut:=mlmdQPut+1;
        lastAccepted:=rxSeq;
        stopped:=FALSE;
        SendAck rxSeq;
    ENDPROC

    ! A refused motion: stop the robot (a stream with a hole must not go on) and say why.
    PROC Refuse(num code,string text)
        RequestStop;
        SendError rxSeq,code,text;
    ENDPROC

    ! DONE for every command the motion task finished; ERROR once for a motion fault.
    PROC ReportProgress()
        VAR num slot;
        WHILE reportedTaken<mlmdQTaken DO
            slot:=(reportedTaken MOD MLMD_CAP)+1;
            reportedTaken:=reportedTaken+1;
            IF helloDone THEN
                Header T_DONE,mlmdQSeq{slot},28;
                PackRawBytes Depth(),tx,13\IntX:=UINT;
                PackRawBytes StateNow(),tx,15\IntX:=UINT;
                PackJoints 17;
                SocketSend client\RawData:=tx;
            ENDIF
        ENDWHILE
        IF mlmdState=S_FAULT AND NOT faultSent AND helloDone THEN
            faultSent:=TRUE;
            SendErrorSeq mlmdFaultSeq,E_MOTION_FAULT,"motion error "+NumToStr(mlmdFaultCode,0);
            RequestStop;
        ENDIF
    ENDPROC

    ! Stop the robot now: the motion task's trap does StopMove, ClearPath and empties
    ! the queue; this task waits for it to be done.
    PROC RequestStop()
        VAR bool late;
        VAR jointtarget now;
        ! first hide the queue from the motion task, then interrupt it
        mlmdQPut:=0;
        mlmdStopReq:=mlmdStopReq+1;
        WaitUntil mlmdStopAck=mlmdStopReq\MaxTime:=2\TimeFlag:=late;
        IF late THEN
            ! the motion task is not running (stopped program): nothing moves under
            ! program control; empty its side of the queue for it
            mlmdQTaken:=0;
        ENDIF
        reportedTaken:=0;
        now:=CJointT(\TaskName:=MLMD_MOTION_TASK);
        plannedEnd{1}:=now.robax.rax_1;
        plannedEnd{2}:=now.robax.rax_2;
        plannedEnd{3}:=now.robax.rax_3;
        plannedEnd{4}:=now.robax.rax_4;
        plannedEnd{5}:=now.robax.rax_5;
        plannedEnd{6}:=now.robax.rax_6;
        stopped:=TRUE;
    ENDPROC

    PROC LosePc()
        helloDone:=FALSE;
        IF Depth()>0 OR mlmdState=S_MOVING THEN
            RequestStop;
        ENDIF
    ENDPROC

    FUNC num Depth()
        IF mlmdQPut<=mlmdQTaken RETURN 0;
        RETURN mlmdQPut-mlmdQTaken;
    ENDFUNC

    FUNC num StateNow()
        IF mlmdState=S_FAULT RETURN S_FAULT;
        IF stopped AND Depth()=0 RETURN S_STOPPED;
        IF Depth()>0 RETURN S_MOVING;
        RETURN S_IDLE;
    ENDFUNC

    ! ---------------------------------------------------------------- replies
    PROC Header(num type,dnum seq,num payload)
        ClearRawBytes tx;
        PackRawBytes NumToDnum(8+payload),tx,1\IntX:=UDINT;
        PackRawBytes type,tx,5\IntX:=UINT;
        PackRawBytes 0,tx,7\IntX:=UINT;
        PackRawBytes seq,tx,9\IntX:=UDINT;
    ENDPROC

    PROC PackJoints(num at)
        VAR jointtarget now;
        now:=CJointT(\TaskName:=MLMD_MOTION_TASK);
        PackRawBytes now.robax.rax_1,tx,at\Float4;
        PackRawBytes now.robax.rax_2,tx,at+4\Float4;
        PackRawBytes now.robax.rax_3,tx,at+8\Float4;
        PackRawBytes now.robax.rax_4,tx,at+12\Float4;
        PackRawBytes now.robax.rax_5,tx,at+16\Float4;
        PackRawBytes now.robax.rax_6,tx,at+20\Float4;
    ENDPROC

    PROC SendAck(dnum seq)
        Header T_ACK,seq,8;
        PackRawBytes Depth(),tx,13\IntX:=UINT;
        PackRawBytes MLMD_CAP,tx,15\IntX:=UINT;
        PackRawBytes mlmdLastDone,tx,17\IntX:=UDINT;
        SocketSend client\RawData:=tx;
    ENDPROC

    PROC SendStatus(dnum seq)
        Header T_STATUS,seq,36;
        PackRawBytes StateNow(),tx,13\IntX:=UINT;
        PackRawBytes Depth(),tx,15\IntX:=UINT;
        PackRawBytes lastAccepted,tx,17\IntX:=UDINT;
        PackRawBytes mlmdLastDone,tx,21\IntX:=UDINT;
        PackJoints 25;
        SocketSend client\RawData:=tx;
    ENDPROC

    PROC SendError(dnum seq,num code,string text)
        SendErrorSeq seq,code,text;
    ENDPROC

    PROC SendErrorSeq(dnum seq,num code,string text)
        VAR num n;
        n:=StrLen(text);
        Header T_ERROR,seq,4+n;
        PackRawBytes code,tx,13\IntX:=UINT;
        PackRawBytes n,tx,15\IntX:=UINT;
        IF n>0 PackRawBytes text,tx,17\ASCII;
        SocketSend client\RawData:=tx;
    ENDPROC
ENDMODULE
